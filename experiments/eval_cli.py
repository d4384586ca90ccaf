"""`agentic-exec eval`: command-line front end of experiments.eval_report (options from EvalConfig)."""

from __future__ import annotations

import argparse
from pathlib import Path

#: Flags that are not --field-name.
FLAGS = {"references_dir": "--references"}


def frozen_option():
    """--frozen NAME=BACKEND[,KEY=VALUE...], repeatable (eval and its preset headroom)."""
    from agentic_exec.settings_cli import TextOption
    from experiments.grid import FrozenPolicy

    return TextOption(
        FrozenPolicy.parse,
        lambda frozen: " ".join(f.spec() for f in frozen),
        metavar="NAME=BACKEND[,KEY=VALUE...]",
        repeated=True,
    )


def with_default_references(values: dict) -> dict:
    """`values` with references_dir ./references when none was given and that directory exists."""
    if "references_dir" not in values and Path("references").is_dir():
        values["references_dir"] = Path("references")
    return values


def _text_options() -> dict:
    from agentic_exec.settings_cli import TextOption, comma_separated

    listed = TextOption(comma_separated, ",".join)
    return {
        "frozen": frozen_option(),
        "suites": listed,
        "tasks": TextOption(str, str, metavar="TASKS|SUITE:TASKS[,...]"),
        "settings": listed,
        "supervisors": TextOption(comma_separated, ",".join, metavar="NAME|PATH|NAME=PATH[,...]"),
        "run_dir": TextOption(Path, lambda _: "runs/<time>-eval"),
        "training": training_option(),
        "adopt": TextOption(
            lambda text: [Path(p) for p in comma_separated(text)],
            lambda runs: ",".join(map(str, runs)) or "none",
            metavar="RUN_DIR[,...]",
        ),
    }


def training_option():
    """--training LABEL=RUN[,RUN...], repeatable (eval and report)."""
    from agentic_exec.settings_cli import TextOption
    from experiments.learning_curves import parse_runs

    def parse(text: str) -> str:
        parse_runs(text)  # its ValueError names the expected form
        return text

    return TextOption(parse, lambda specs: " ".join(specs) or "none", metavar="LABEL=RUN[,RUN...]", repeated=True)


def add_parser(subparsers) -> argparse.ArgumentParser:
    from agentic_exec.settings_cli import add_model_options
    from experiments.grid import EvalConfig

    parser = subparsers.add_parser(
        "eval",
        help="Table I and the analyses: frozen policies without and with each supervisor on chosen suites, settings",
        description="Run the same paired episodes (initial state, disturbance schedule, policy seed) for every "
        "frozen policy, setting and supervisor on the chosen suites, in parallel workers, then write into the run "
        "directory Table I (table1.md/.csv/.json: success without (always-execute) and with each supervisor, the "
        "paired difference with its 95% interval, per-task rows, the average difference per suite beside the "
        "paper's), a degradation label for every non-EXECUTE decision (labels.jsonl), Figure 6 "
        "(figure6.png/.json), the analyses (Tables III, IV and Figures 3, 7; Figure 5 with --training) and "
        "report.html, which shows them all (`agentic-exec report RUN_DIR` rebuilds them without simulating). "
        "always-execute is added to --supervisors when missing: it is the 'w/o' column. "
        "Stopped (Ctrl-C), the same command with the same --run-dir continues; finished episodes are never run "
        "again. docs/evaluation.md.",
        epilog="example: agentic-exec eval --suites libero_spatial --tasks 0-2 --episodes 10 --workers 2 "
        "--run-dir runs/eval-spatial",
    )
    add_model_options(parser, EvalConfig, flags=FLAGS, text=_text_options())
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    return parser


def config_from_args(args: argparse.Namespace):
    from agentic_exec.contract import ALWAYS_EXECUTE
    from agentic_exec.settings_cli import model_overrides
    from experiments.grid import EvalConfig

    values = model_overrides(args, EvalConfig)
    if "supervisors" in values and ALWAYS_EXECUTE not in values["supervisors"]:
        values["supervisors"] = [ALWAYS_EXECUTE, *values["supervisors"]]
    return EvalConfig(**with_default_references(values))


def run(args: argparse.Namespace) -> int:
    from agentic_exec.job_cli import report_console, run_job
    from experiments.eval_report import run_eval
    from experiments.grid import EvalConfig

    def report(cfg, summary) -> None:
        console = report_console(200)
        print((cfg.run_dir / "table1.md").read_text())
        minutes = summary["table"]["wall_s"] / 60
        console.print(
            f"{minutes:.1f} min in all; {summary['labels']} decisions labelled; written: {', '.join(summary['files'])}"
        )

    return run_job(
        "eval",
        lambda: config_from_args(args),
        lambda cfg: run_eval(cfg, progress=not args.no_progress),
        report,
        models=(EvalConfig,),
        flags=FLAGS,
        interrupted=lambda cfg: f"run the same command with --run-dir {cfg.run_dir} to resume",
        failed=lambda cfg: f"(resume with --run-dir {cfg.run_dir})",
    )

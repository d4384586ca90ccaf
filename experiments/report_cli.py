"""`agentic-exec report RUN_DIR`: rebuild every table and figure of an `agentic-exec eval` run
directory and its report.html from the stored episodes and training logs, without simulating
(`experiments.eval_report.write_report`, what `eval` itself ends with)."""

from __future__ import annotations

import argparse
from pathlib import Path

#: The EvalConfig fields the report may override: they change the analyses, not the episodes.
OVERRIDES = ("delta_steps", "training", "training_window")


def add_parser(subparsers) -> argparse.ArgumentParser:
    from experiments.eval_cli import training_option

    parser = subparsers.add_parser(
        "report",
        help="rebuild an eval run's tables, figures and report.html from its stored episodes (no simulation)",
        description="Read an `agentic-exec eval` run directory (its eval_config.json, every finished episode and "
        "episode file) and write again Table I (table1.md/.csv/.json), the degradation labels and Figure 6, "
        "Table III (q change after each decision), Table IV (recoveries and length on successful episodes), "
        "Figures 3 and 7 (q scores replayed from the stored steps), Figure 5 (training curves, with --training) "
        "and report.html, which shows them all on one page. Nothing is simulated; an unfinished run is reported "
        "on the episodes every supervisor finished. The options below override the run's own for this report "
        "only (its eval_config.json is not changed). docs/evaluation.md.",
        epilog="example: agentic-exec report runs/eval --training 'DAgger=runs/d-s0,runs/d-s1,runs/d-s2'",
    )
    parser.add_argument("run_dir", type=Path, metavar="RUN_DIR", help="an agentic-exec eval run directory")
    parser.add_argument(
        "--delta-steps",
        type=int,
        default=None,
        metavar="N",
        help="Table III: nominal steps after each decision at which the q change is measured (default: the run's, 10)",
    )
    parser.add_argument(
        "--training",
        action="append",
        default=None,
        type=training_option().parse,
        metavar="LABEL=RUN[,RUN...]",
        help="Figure 5: train run directories of one configuration, one per seed (repeat for several; default: "
        "the run's --training, else no Figure 5)",
    )
    parser.add_argument(
        "--training-window",
        type=int,
        default=None,
        metavar="N",
        help="Figure 5: metrics rows in each run's running mean (default: the run's, 1)",
    )
    return parser


def config_from_args(args: argparse.Namespace):
    """The run's EvalConfig with this command's overrides; ValueError (one line) when RUN_DIR is
    no eval run directory or the result is no valid config."""
    from pydantic import ValidationError

    from agentic_exec.settings_cli import describe_validation_error
    from experiments.grid import CONFIG_FILE, EvalConfig, read_config

    run_dir: Path = args.run_dir
    if not run_dir.exists():
        raise ValueError(f"{run_dir}: no such directory")
    if not run_dir.is_dir():
        raise ValueError(f"{run_dir} is not a directory")
    if not (run_dir / CONFIG_FILE).is_file():
        raise ValueError(f"{run_dir} is not an agentic-exec eval run directory (it has no {CONFIG_FILE})")
    try:
        cfg = read_config(run_dir)
    except ValidationError as exc:  # a config this version refuses
        raise ValueError(f"{run_dir / CONFIG_FILE}: {describe_validation_error(exc)}") from exc
    except ValueError as exc:  # not JSON
        raise ValueError(f"{run_dir / CONFIG_FILE}: {exc}") from exc
    overrides = {k: getattr(args, k) for k in OVERRIDES if getattr(args, k) is not None}
    return EvalConfig(**{**cfg.model_dump(), **overrides}) if overrides else cfg


def run(args: argparse.Namespace) -> int:
    from agentic_exec.job_cli import report_console, run_job
    from experiments.eval_report import write_report
    from experiments.grid import EvalConfig

    def report(cfg, summary) -> None:
        console = report_console(200)
        missing = summary["episodes_without_file"]
        if missing:
            console.print(
                f"[yellow]{missing} finished episodes have no episode file: left out of the analyses[/yellow]"
            )
        console.print(f"{summary['labels']} decisions labelled; written: {', '.join(summary['files'])}")
        console.print(f"report: {summary['report']}")

    return run_job(
        "report",
        lambda: config_from_args(args),
        write_report,
        report,
        models=(EvalConfig,),
        failures=(RuntimeError, ValueError, OSError),
    )

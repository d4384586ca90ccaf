"""`agentic-exec headroom`: command-line front end of experiments.headroom (options from HeadroomConfig)."""

from __future__ import annotations

import argparse
from pathlib import Path

from experiments.eval_cli import FLAGS  # eval's flags: headroom is its preset


def _text_options() -> dict:
    """The fields set in a text form of their own rather than JSON (`--tasks libero_object:0-2`)."""
    from agentic_exec.settings_cli import TextOption, comma_separated
    from experiments.eval_cli import frozen_option
    from experiments.grid import format_tasks, parse_tasks

    listed = TextOption(comma_separated, ",".join)
    return {
        "frozen": frozen_option(),
        "tasks": TextOption(parse_tasks, format_tasks, metavar="SUITE:TASKS[,SUITE:TASKS...]"),
        "settings": listed,
        "supervisors": listed,
        "run_dir": TextOption(Path, lambda _: "runs/<time>-headroom"),
    }


def add_parser(subparsers) -> argparse.ArgumentParser:
    from agentic_exec.settings_cli import add_model_options
    from experiments.headroom import HeadroomConfig

    parser = subparsers.add_parser(
        "headroom",
        help="measure how much always-execute, the threshold rule and the oracle get out of each frozen policy",
        description="Run the same paired episodes of the chosen tasks for every frozen policy, setting (standard, "
        "disturbance) and supervisor (always-execute, threshold, oracle), then write a Markdown table with 95% "
        "confidence intervals, paired differences against always-execute and how the failures ended "
        "(docs/results/headroom.md, with a .png plot and a .json summary). The same --run-dir resumes.",
    )
    add_model_options(parser, HeadroomConfig, flags=FLAGS, text=_text_options())
    parser.add_argument(
        "--diffusion-checkpoint",
        type=Path,
        metavar="PATH",
        help=(
            "also measure backend diffusion serving this checkpoint, or a policy library (a directory of "
            "checkpoints, one per task) for several tasks (diffusion=diffusion,checkpoint=PATH)"
        ),
    )
    parser.add_argument("--no-progress", action="store_true", help="no progress bars")
    return parser


def config_from_args(args: argparse.Namespace):
    from agentic_exec.settings_cli import model_overrides
    from experiments.eval_cli import with_default_references
    from experiments.headroom import HeadroomConfig, diffusion_policy

    values = model_overrides(args, HeadroomConfig)
    if args.diffusion_checkpoint is not None:
        frozen = values.get("frozen") or HeadroomConfig.model_fields["frozen"].get_default(call_default_factory=True)
        values["frozen"] = [*frozen, diffusion_policy(args.diffusion_checkpoint)]
    return HeadroomConfig(**with_default_references(values))


def run(args: argparse.Namespace) -> int:
    from agentic_exec.job_cli import report_console, run_job
    from experiments.headroom import HeadroomConfig, run_headroom

    def report(cfg, summary) -> None:
        print(cfg.output.read_text())
        report_console(200).print(f"{summary['wall_s'] / 60:.1f} min; report {cfg.output}; rollouts in {cfg.run_dir}")

    return run_job(
        "headroom",
        lambda: config_from_args(args),
        lambda cfg: run_headroom(cfg, progress=not args.no_progress),
        report,
        models=(HeadroomConfig,),
        flags=FLAGS,
        interrupted=lambda cfg: f"run the same command with --run-dir {cfg.run_dir} to resume",
        failed=lambda cfg: f"(resume with --run-dir {cfg.run_dir})",
    )

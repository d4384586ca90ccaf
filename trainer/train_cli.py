"""`agentic-exec train`: command-line front end of trainer.train (options from TrainConfig)."""

from __future__ import annotations

import argparse
import sys


def add_parser(subparsers) -> argparse.ArgumentParser:
    from agentic_exec.settings_cli import add_model_options
    from trainer.train import TrainConfig

    parser = subparsers.add_parser(
        "train",
        help="train an agentic policy for one LIBERO task and compare it with always-execute and threshold",
        description="Start the services as local processes (action server, supervisor, trainer), collect reference "
        "libraries if missing, train the agentic policy with PPO for --decisions decisions, then evaluate it against "
        "always-execute and the threshold rule on the same episodes in the standard and the disturbance setting. "
        "Prints a table with 95% confidence intervals and writes success.png, training_curve.png, summary.json, "
        "checkpoints/ and tensorboard/ (tensorboard --logdir RUN/tensorboard) into the run directory.",
    )
    add_model_options(parser, TrainConfig)
    parser.add_argument("--no-progress", action="store_true", help="no progress bars")
    return parser


def run(args: argparse.Namespace) -> int:
    from pydantic import ValidationError
    from rich.console import Console

    from agentic_exec.logs import configure_job_logging
    from agentic_exec.settings_cli import describe_validation_error, model_overrides
    from trainer.evaluation import comparison_table
    from trainer.train import TrainConfig, run_train

    configure_job_logging()
    console = Console(stderr=True)
    try:
        cfg = TrainConfig(**model_overrides(args, TrainConfig))
    except ValidationError as exc:
        console.print(f"[red]error:[/red] {describe_validation_error(exc)}")
        return 2
    try:
        summary = run_train(cfg, progress=not args.no_progress)
    except KeyboardInterrupt:
        console.print("[yellow]interrupted[/yellow]; checkpoints so far are in the run directory")
        return 130
    except (RuntimeError, ValueError) as exc:
        console.print(f"[red]train failed:[/red] {exc}")
        return 1
    out = Console() if sys.stdout.isatty() else Console(width=160)
    title = f"{summary['suite']} task {summary['task']}: learned vs. baselines ({summary['decisions']} decisions)"
    out.print(comparison_table(summary["rows"], title))
    t = summary["timings"]
    out.print(
        f"wall {t['wall_s']:.0f} s (references {t['references_s']:.0f}, training {t['training_s']:.0f}, "
        f"evaluation {t['evaluation_s']:.0f}); run directory {summary['run_dir']}"
    )
    return 0

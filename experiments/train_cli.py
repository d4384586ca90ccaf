"""`agentic-exec train`: command-line front end of experiments.train (options from TrainConfig)."""

from __future__ import annotations

import argparse


def add_parser(subparsers) -> argparse.ArgumentParser:
    from agentic_exec.settings_cli import add_model_options
    from experiments.train import TrainConfig

    parser = subparsers.add_parser(
        "train",
        help="train one agentic policy for LIBERO tasks of a suite and compare it with always-execute and threshold",
        description="Start the services as local processes (action server, supervisor, trainer), collect reference "
        "libraries if missing, train one agentic policy with PPO for --decisions decisions on the --tasks of a suite "
        "(episodes dealt round-robin over them), then evaluate it against always-execute and the threshold rule on the "
        "same episodes in the standard and the disturbance setting, per task of --eval-tasks and pooled. "
        "Prints a table with 95% confidence intervals and writes success.png, training_curve.png, summary.json, "
        "checkpoints/ and tensorboard/ (tensorboard --logdir RUN/tensorboard) into the run directory.",
    )
    add_model_options(parser, TrainConfig)
    parser.add_argument("--no-progress", action="store_true", help="no progress bars")
    return parser


def run(args: argparse.Namespace) -> int:
    from agentic_exec.job_cli import report_console, run_job
    from agentic_exec.settings_cli import model_overrides
    from experiments.evaluation import comparison_table, modes_table, verdicts
    from experiments.train import TrainConfig, run_train

    def report(cfg, summary) -> None:
        out = report_console()
        from agentic_exec.suites import format_task_range

        trained = f"tasks {format_task_range(summary['tasks'])}"
        if summary["eval_tasks"] != summary["tasks"]:
            trained += f", evaluated on tasks {format_task_range(summary['eval_tasks'])}"
        title = f"{summary['suite']} {trained}: learned vs. baselines ({summary['decisions']} decisions)"
        out.print(comparison_table(summary["rows"], title))
        if summary.get("modes_by_outcome"):
            out.print(modes_table(summary["modes_by_outcome"], "where each supervisor intervened"))
        for line in verdicts(summary["rows"]):
            out.print(line)
        for task, why in summary.get("without_library", {}).items():
            out.print(f"[yellow]task {task} ran without a reference library ({why}): q_global held at 1[/yellow]")
        t = summary["timings"]
        out.print(
            f"wall {t['wall_s']:.0f} s (references {t['references_s']:.0f}, training {t['training_s']:.0f}, "
            f"evaluation {t['evaluation_s']:.0f}); run directory {summary['run_dir']}"
        )

    return run_job(
        "train",
        lambda: TrainConfig(**model_overrides(args, TrainConfig)),
        lambda cfg: run_train(cfg, progress=not args.no_progress),
        report,
        models=(TrainConfig,),
        interrupted=lambda cfg: "checkpoints so far are in the run directory",
    )

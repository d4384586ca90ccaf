"""`agentic-exec headroom`: command-line front end of trainer.headroom."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path


def add_parser(subparsers) -> argparse.ArgumentParser:
    from agentic_exec.contract import POLICY_NAMES
    from trainer.headroom import DEFAULT_FROZEN, DEFAULT_TASKS, SETTINGS, HeadroomConfig

    fields = HeadroomConfig.model_fields
    parser = subparsers.add_parser(
        "headroom",
        help="measure how much always-execute, the threshold rule and the oracle get out of each frozen policy",
        description="Run the same paired episodes of the chosen tasks for every frozen policy, setting (standard, "
        "disturbance) and supervisor (always-execute, threshold, oracle), then write a Markdown table with 95% "
        "confidence intervals, paired differences against always-execute and how the failures ended "
        "(docs/results/headroom.md, with a .png plot and a .json summary). The same --run-dir resumes.",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    parser.add_argument(
        "--frozen",
        action="append",
        metavar="NAME=BACKEND[,KEY=VALUE...]",
        help=f"a frozen policy, repeatable; replaces the defaults {', '.join(DEFAULT_FROZEN)}",
    )
    parser.add_argument(
        "--diffusion-checkpoint",
        type=Path,
        metavar="PATH",
        help=(
            "also measure backend diffusion serving this checkpoint, or a policy library (a directory of "
            "checkpoints, one per task) for several tasks (diffusion=diffusion,checkpoint=PATH)"
        ),
    )
    parser.add_argument("--tasks", default=DEFAULT_TASKS, help="SUITE:TASKS[,SUITE:TASKS...], e.g. libero_object:0-2")
    parser.add_argument("--episodes", type=int, default=fields["episodes"].default, help=fields["episodes"].description)
    parser.add_argument("--settings", default=",".join(SETTINGS), help="comma-separated: standard, disturbance")
    parser.add_argument(
        "--supervisors", default=",".join(POLICY_NAMES), help="comma-separated; the first is the paired baseline"
    )
    parser.add_argument("--seed", type=int, default=0, help=fields["seed"].description)
    parser.add_argument("--workers", type=int, default=fields["workers"].default, help=fields["workers"].description)
    parser.add_argument("--max-steps", type=int, help=fields["max_steps"].description)
    parser.add_argument(
        "--references",
        type=Path,
        help="reference libraries for the threshold rule's q_global (default ./references if any)",
    )
    parser.add_argument("--run-dir", type=Path, help="where the rollouts go (default runs/<time>-headroom); resumes")
    parser.add_argument("--output", type=Path, default=fields["output"].default, help=fields["output"].description)
    parser.add_argument("--no-progress", action="store_true", help="no progress bars")
    return parser


def config_from_args(args: argparse.Namespace):
    from trainer.headroom import DEFAULT_FROZEN, FrozenPolicy, HeadroomConfig, diffusion_policy, parse_tasks

    frozen = [FrozenPolicy.parse(s) for s in (args.frozen or DEFAULT_FROZEN)]
    if args.diffusion_checkpoint is not None:
        frozen.append(diffusion_policy(args.diffusion_checkpoint))
    values = dict(
        frozen=frozen,
        tasks=parse_tasks(args.tasks),
        episodes=args.episodes,
        settings=[s.strip() for s in args.settings.split(",") if s.strip()],
        supervisors=[s.strip() for s in args.supervisors.split(",") if s.strip()],
        seed=args.seed,
        workers=args.workers,
        max_steps=args.max_steps,
        references_dir=args.references or (Path("references") if Path("references").is_dir() else None),
        output=args.output,
    )
    if args.run_dir is not None:
        values["run_dir"] = args.run_dir
    return HeadroomConfig(**values)


def run(args: argparse.Namespace) -> int:
    from rich.console import Console

    from agentic_exec.logs import configure_job_logging
    from agentic_exec.settings_cli import describe_validation_error

    configure_job_logging()
    console = Console(stderr=True)
    from pydantic import ValidationError

    from trainer.headroom import run_headroom

    try:
        cfg = config_from_args(args)
    except ValidationError as exc:
        console.print(f"[red]error:[/red] {describe_validation_error(exc)}")
        return 2
    except ValueError as exc:
        console.print(f"[red]error:[/red] {exc}")
        return 2
    try:
        summary = run_headroom(cfg, progress=not args.no_progress)
    except KeyboardInterrupt:
        console.print(f"[yellow]interrupted[/yellow]; run the same command with --run-dir {cfg.run_dir} to resume")
        return 130
    except (RuntimeError, ValueError) as exc:
        console.print(f"[red]headroom failed:[/red] {exc} (resume with --run-dir {cfg.run_dir})")
        return 1
    out = Console() if sys.stdout.isatty() else Console(width=200)
    print(cfg.output.read_text())
    out.print(f"{summary['wall_s'] / 60:.1f} min; report {cfg.output}; rollouts in {cfg.run_dir}")
    return 0

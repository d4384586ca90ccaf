"""`agentic-exec train-policy diffusion`: train a Diffusion Policy on one task's demonstrations
(options from `TrainPolicyConfig`; the training itself is `train.train_policy`)."""

from __future__ import annotations

import argparse
import sys

#: Policy kinds `train-policy` can train.
KINDS = ("diffusion",)


def add_parser(subparsers) -> argparse.ArgumentParser:
    from agentic_exec.settings_cli import add_model_options
    from services.backends.diffusion.settings import TrainPolicyConfig

    parser = subparsers.add_parser(
        "train-policy",
        help="train a frozen low-level policy (a Diffusion Policy) on demonstrations",
        description="Train a Diffusion Policy on the demonstrations of one task (record-demos output, or a LIBERO "
        "HDF5 file), on the CPU, with a progress bar. Writes the checkpoint (config.json + model.safetensors), "
        "loss_curve.png, losses.jsonl and train_summary.json into --out; serve it with "
        "`agentic-exec serve --backend diffusion --option checkpoint=OUT` (docs/diffusion_policy.md).",
    )
    parser.add_argument("kind", choices=KINDS, help="policy to train")
    add_model_options(parser, TrainPolicyConfig)
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    return parser


def run(args: argparse.Namespace) -> int:
    from pydantic import ValidationError
    from rich.console import Console

    from agentic_exec.demos import DemoError
    from agentic_exec.logs import configure_job_logging
    from agentic_exec.settings_cli import describe_validation_error, model_overrides, name_flags
    from services.backends.diffusion.settings import TrainPolicyConfig

    configure_job_logging()
    console = Console(stderr=True)
    try:
        cfg = TrainPolicyConfig(**model_overrides(args, TrainPolicyConfig))
    except ValidationError as exc:
        console.print(f"[red]error:[/red] {name_flags(describe_validation_error(exc), TrainPolicyConfig)}")
        return 2
    from services.backends.diffusion.train import train_policy

    try:
        summary = train_policy(cfg, progress=not args.no_progress)
    except KeyboardInterrupt:
        console.print(f"[yellow]interrupted[/yellow]; the last checkpoint written is in {cfg.out}")
        return 130
    except (DemoError, KeyError, ValueError) as exc:
        console.print(f"[red]train-policy failed:[/red] {exc}")
        return 1
    out = sys.stdout
    print(
        f"trained {summary['steps']} steps in {summary['train_s']:.0f} s ({summary['s_per_step']:.3f} s/step) on "
        f"{summary['demonstrations']} demonstrations ({summary['samples']} windows, obs_dim {summary['obs_dim']}, "
        f"{summary['parameters'] / 1e6:.2f}M parameters); loss {summary['first_loss']:.4f} -> "
        f"{summary['final_loss']:.4f}",
        file=out,
    )
    print(
        f"checkpoint {cfg.out} (serve: agentic-exec serve --backend diffusion --option checkpoint={cfg.out})", file=out
    )
    return 0

"""`agentic-exec train-policy diffusion`: train a Diffusion Policy on one task's demonstrations
(options from `TrainPolicyConfig`; the training itself is `train.train_policy`)."""

from __future__ import annotations

import argparse

#: Policy kinds `train-policy` can train.
KINDS = ("diffusion",)


def add_parser(subparsers) -> argparse.ArgumentParser:
    from pathlib import Path

    from agentic_exec.settings_cli import TextOption, add_model_options
    from services.backends.diffusion.settings import TrainPolicyConfig

    parser = subparsers.add_parser(
        "train-policy",
        help="train a frozen low-level policy (a Diffusion Policy) on demonstrations",
        description="Train a Diffusion Policy on the demonstrations of one task (record-demos output, or LIBERO "
        "HDF5 files; repeat --demos for several), or one task-conditioned policy on those of several tasks (e.g. "
        "--demos DIR, a directory of a suite's files), on the CPU, with a progress bar. Writes the checkpoint "
        "(config.json + model.safetensors), loss_curve.png, losses.jsonl and train_summary.json into --out; "
        "serve it with "
        "`agentic-exec serve --backend diffusion --option checkpoint=OUT` (docs/diffusion_policy.md).",
    )
    parser.add_argument("kind", choices=KINDS, help="policy to train")
    add_model_options(
        parser,
        TrainPolicyConfig,
        text={"demos": TextOption(parse=Path, show=lambda v: " ".join(map(str, v)), metavar="FILE", repeated=True)},
    )
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    return parser


def run(args: argparse.Namespace) -> int:
    from agentic_exec.job_cli import run_job
    from agentic_exec.settings_cli import model_overrides
    from services.backends.diffusion.settings import TrainPolicyConfig

    def train(cfg: TrainPolicyConfig) -> dict:
        from services.backends.diffusion.train import train_policy  # torch and diffusers: only now

        return train_policy(cfg, progress=not args.no_progress)

    def report(cfg, summary) -> None:
        print(
            f"trained {summary['steps']} steps in {summary['train_s']:.0f} s ({summary['s_per_step']:.3f} s/step) on "
            f"{summary['demonstrations']} demonstrations"
            + (f" of {len(summary['tasks'])} tasks (one task-conditioned policy)" if summary["tasks"] else "")
            + f" ({summary['samples']} windows, obs_dim {summary['obs_dim']}, "
            f"{summary['parameters'] / 1e6:.2f}M parameters); loss {summary['first_loss']:.4f} -> "
            f"{summary['final_loss']:.4f}"
        )
        print(f"checkpoint {cfg.out} (serve: agentic-exec serve --backend diffusion --option checkpoint={cfg.out})")

    return run_job(
        "train-policy",
        lambda: TrainPolicyConfig(**model_overrides(args, TrainPolicyConfig)),
        train,
        report,
        models=(TrainPolicyConfig,),
        failures=(KeyError, ValueError),  # DemoError is a ValueError
        interrupted=lambda cfg: f"the last checkpoint written is in {cfg.out}; the same command resumes from it",
    )

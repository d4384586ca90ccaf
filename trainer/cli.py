"""`agentic-exec trainer`: run the trainer service (PPO on episodes that supervisors submit).

Every option comes from `trainer.settings.TrainerSettings` (its defaults and help), and each
also reads AGENTIC_EXEC_TRAINER_<NAME> from the environment (options win).
"""

from __future__ import annotations

import argparse
import logging
import sys


def add_parser(subparsers) -> argparse.ArgumentParser:
    from agentic_exec.settings_cli import add_model_options
    from trainer.settings import TrainerSettings

    parser = subparsers.add_parser(
        "trainer",
        help="run the trainer service (gRPC) that learns the agentic policy with PPO",
        description="Serve agentic_exec.v1.Trainer (plus health and reflection): supervisors submit finished "
        "training episodes, the trainer runs PPO, checkpoints, and streams every new policy version to them. "
        "Started on a checkpoint directory that holds checkpoints, it resumes from the newest with a new "
        "generation. Logs 'trainer listening on HOST:PORT' once bound; SIGTERM/SIGINT stop it and exit 0.",
    )
    add_model_options(parser, TrainerSettings)
    parser.add_argument("--log-level", default="INFO", choices=["DEBUG", "INFO", "WARNING", "ERROR"])
    return parser


def run(args: argparse.Namespace) -> int:
    from pydantic import ValidationError

    from agentic_exec.method.network import CheckpointError
    from agentic_exec.settings_cli import describe_validation_error, model_overrides
    from trainer.server import serve
    from trainer.settings import TrainerSettings

    logging.basicConfig(level=args.log_level, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    try:
        settings = TrainerSettings.from_env(**model_overrides(args, TrainerSettings))
    except ValidationError as exc:
        return _fail(f"invalid settings: {describe_validation_error(exc)}")
    except ValueError as exc:
        return _fail(str(exc))
    try:
        return serve(settings)
    except (CheckpointError, ValueError, RuntimeError, OSError) as exc:
        return _fail(str(exc))


def _fail(message: str) -> int:
    print(f"agentic-exec trainer: error: {message}", file=sys.stderr)
    return 2

"""`agentic-exec supervise`: run the supervisor (gRPC Supervisor service for simulation workers).

add_parser() registers the subcommand; run() builds SupervisorSettings from the environment
(AGENTIC_EXEC_SUPERVISOR_*) overridden by the options given, and calls serve(). Configuration
mistakes (unknown policy, bad checkpoint, invalid value) print one line and return exit code 2.
"""

from __future__ import annotations

import argparse
import logging
import sys


def add_parser(subparsers: argparse._SubParsersAction) -> argparse.ArgumentParser:
    """Register `supervise` on an argparse subparsers object; parsed arguments go to run()."""
    parser = subparsers.add_parser(
        "supervise",
        help="run the supervisor (gRPC) hosting the agentic policy",
        description="Serve agentic_exec.v1.Supervisor (plus health and reflection): one stream per episode, "
        "a Directive after every K-th nominal step. Logs 'supervisor listening on HOST:PORT' once bound; "
        "SIGTERM/SIGINT drain and exit 0. Every option also reads AGENTIC_EXEC_SUPERVISOR_<NAME> from the "
        "environment (options win); defaults below apply when neither is given.",
    )
    from agentic_exec.settings_cli import add_model_options
    from services.supervisor.settings import SupervisorSettings

    add_model_options(
        parser, SupervisorSettings, skip=("api_token",), flags={"references_dir": "--references", "grace_s": "--grace"}
    )
    parser.add_argument("--no-rest", action="store_true", help="serve no REST API")
    parser.add_argument("--log-level", default="INFO", choices=["DEBUG", "INFO", "WARNING", "ERROR"])
    return parser


def _fail(message: str) -> int:
    print(f"agentic-exec supervise: error: {message}", file=sys.stderr)
    return 2


def run(args: argparse.Namespace) -> int:
    """Run the supervisor described by parsed `supervise` arguments; returns the exit code."""
    # Imported here so `agentic-exec --help` stays fast and does not import torch or gRPC.
    from pydantic import ValidationError

    from agentic_exec.method.network import CheckpointError
    from agentic_exec.settings_cli import describe_validation_error, model_overrides
    from services.supervisor.server import SupervisorSettings, serve

    logging.basicConfig(level=args.log_level, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    try:
        given = model_overrides(args, SupervisorSettings)
        settings = SupervisorSettings.from_env(no_rest=args.no_rest, **given)
    except ValidationError as exc:
        return _fail(f"invalid settings: {describe_validation_error(exc)}")
    except ValueError as exc:
        return _fail(str(exc))
    try:
        return serve(settings)
    except (CheckpointError, FileNotFoundError, ValueError, RuntimeError) as exc:
        return _fail(str(exc))

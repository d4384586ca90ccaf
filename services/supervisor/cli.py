"""`agentic-exec supervise`: run the supervisor (gRPC Supervisor service for simulation workers).

add_parser() registers the subcommand; run() builds SupervisorSettings from the environment
(AGENTIC_EXEC_SUPERVISOR_*) overridden by the options given, and calls serve(). Configuration
mistakes (unknown policy, bad checkpoint, invalid value) print one line and return exit code 2.
"""

from __future__ import annotations

import argparse
import json
import logging
import sys

DEFAULT_PORT = 50052


def _json_object(text: str) -> dict:
    try:
        value = json.loads(text)
    except json.JSONDecodeError as exc:
        raise argparse.ArgumentTypeError(f"not JSON: {exc}") from exc
    if not isinstance(value, dict):
        raise argparse.ArgumentTypeError("must be a JSON object")
    return value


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
    parser.add_argument(
        "--policy",
        help="agentic policy: 'always-execute' (never intervenes; default), 'threshold' (hand-tuned rule on "
        "q_agg) or the PATH of a learned checkpoint (.safetensors)",
    )
    parser.add_argument("--host", help="interface to bind (default 127.0.0.1; 0.0.0.0 for all)")
    parser.add_argument("--port", type=int, help=f"gRPC port; 0 picks a free one (default {DEFAULT_PORT})")
    parser.add_argument(
        "--references",
        dest="references_dir",
        metavar="DIR",
        help="directory of reference libraries (<policy>__<suite>__taskNN.npz); without it q_global stays 1",
    )
    parser.add_argument("--decision-interval", type=int, metavar="K", help="decide every K nominal steps (default 5)")
    parser.add_argument("--history-length", type=int, metavar="L", help="nominal steps the policy sees (default 20)")
    parser.add_argument(
        "--quality",
        type=_json_object,
        metavar="JSON",
        help='QualityConfig overrides, e.g. \'{"lam": 0.6, "window": 12}\' (docs/quality.md)',
    )
    parser.add_argument(
        "--recovery",
        type=_json_object,
        metavar="JSON",
        help='RecoveryConfig overrides, e.g. \'{"retry_horizon": 15, "repair_horizon": 30}\'',
    )
    parser.add_argument(
        "--threshold",
        type=_json_object,
        metavar="JSON",
        help="ThresholdConfig overrides for --policy threshold, e.g. '{\"retry_below\": 0.55}'",
    )
    parser.add_argument(
        "--c-without-library", type=float, metavar="C", help="E_norm constant c for tasks with no library (0.5)"
    )
    parser.add_argument(
        "--trainer",
        metavar="HOST:PORT",
        help="a trainer: training episodes go to it and its new policy versions are swapped in (default: none)",
    )
    parser.add_argument("--max-workers", type=int, help="threads serving streams = most concurrent episodes (64)")
    parser.add_argument("--max-finished", type=int, help="finished sessions kept for inspection (256)")
    parser.add_argument("--grace", dest="grace_s", type=float, help="seconds open streams get on shutdown (5)")
    parser.add_argument("--rest-port", type=int, help="port of the REST API for people and tools (8052; 0: a free one)")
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
    from services.supervisor.server import SupervisorSettings, serve

    logging.basicConfig(level=args.log_level, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    try:
        given = {k: v for k, v in vars(args).items() if k in SupervisorSettings.model_fields}
        settings = SupervisorSettings.from_env(**given)
        if args.no_rest:
            settings = settings.model_copy(update={"rest_port": None})
    except ValidationError as exc:
        problems = "; ".join(f"{'.'.join(map(str, e['loc'])) or 'settings'}: {e['msg']}" for e in exc.errors())
        return _fail(f"invalid settings: {problems}")
    except ValueError as exc:
        return _fail(str(exc))
    try:
        return serve(settings)
    except (CheckpointError, FileNotFoundError, ValueError, RuntimeError) as exc:
        return _fail(str(exc))

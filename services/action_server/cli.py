"""`agentic-exec serve`: run an ActionServer over a backend chosen by name.

add_parser() registers the subcommand; run() builds a ServerConfig from the arguments and
calls serve(). Configuration mistakes (unknown backend, bad option) print one line and
return exit code 2, without a traceback.
"""

from __future__ import annotations

import argparse
import logging
import sys
from typing import Any

from pydantic import ValidationError

from services.action_server.backend import BackendError, known_backends

DEFAULT_PORT = 50051


def parse_option_value(text: str) -> Any:
    """ "3" -> 3, "0.5" -> 0.5, "true"/"false" (any case) -> bool, anything else -> the string."""
    lowered = text.strip().lower()
    if lowered in ("true", "false"):
        return lowered == "true"
    for convert in (int, float):
        try:
            return convert(text)
        except ValueError:
            pass
    return text


def parse_options(pairs: list[str]) -> dict[str, Any]:
    """["KEY=VALUE", ...] -> {KEY: parsed VALUE}; raises ValueError on a pair without "=" or a repeated key."""
    options: dict[str, Any] = {}
    for pair in pairs:
        key, sep, value = pair.partition("=")
        key = key.strip()
        if not sep or not key:
            raise ValueError(f"--option {pair!r} is not KEY=VALUE")
        if key in options:
            raise ValueError(f"--option {key} given twice")
        options[key] = parse_option_value(value)
    return options


def add_parser(subparsers: argparse._SubParsersAction) -> argparse.ArgumentParser:
    """Register `serve` on an argparse subparsers object; parsed arguments go to run()."""
    parser = subparsers.add_parser(
        "serve",
        help="run an ActionServer (gRPC) over a policy backend",
        description="Serve a policy backend over gRPC (agentic_exec.v1.ActionServer, health, reflection). "
        "Logs 'action server listening on HOST:PORT' once bound; SIGTERM/SIGINT drain and exit 0.",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    parser.add_argument(
        "--backend",
        required=True,
        help=f"backend name in the registry; known: {', '.join(known_backends())}",
    )
    parser.add_argument("--host", default="127.0.0.1", help="interface to bind (0.0.0.0 for all)")
    parser.add_argument("--port", type=int, default=DEFAULT_PORT, help="TCP port; 0 picks a free one")
    parser.add_argument(
        "--option",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="backend constructor option, repeatable; VALUE becomes int, float, bool (true/false) or string, "
        "e.g. --option chunk_size=4 --option cameras=agentview:224x224",
    )
    parser.add_argument("--max-workers", type=int, default=8, help="threads serving calls (one per open stream)")
    parser.add_argument("--max-episodes", type=int, default=4096, help="episodes remembered between Reset and Infer")
    parser.add_argument("--grace", type=float, default=5.0, help="seconds in-flight calls get to finish on shutdown")
    parser.add_argument("--log-level", default="INFO", choices=["DEBUG", "INFO", "WARNING", "ERROR"])
    return parser


def _fail(message: str) -> int:
    print(f"agentic-exec serve: error: {message}", file=sys.stderr)
    return 2


def run(args: argparse.Namespace) -> int:
    """Run the server described by parsed `serve` arguments; returns the process exit code."""
    # Imported here so `agentic-exec --help` stays fast and does not start gRPC machinery.
    from services.action_server.server import ServerConfig, backend_from_config, serve

    logging.basicConfig(level=args.log_level, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    if args.backend not in known_backends():
        return _fail(f"unknown backend {args.backend!r}; known backends: {', '.join(known_backends())}")
    try:
        cfg = ServerConfig(
            host=args.host,
            port=args.port,
            backend=args.backend,
            backend_options=parse_options(args.option),
            max_workers=args.max_workers,
            max_episodes=args.max_episodes,
            grace_s=args.grace,
        )
    except ValidationError as exc:
        problems = "; ".join(f"{'.'.join(map(str, e['loc']))}: {e['msg']}" for e in exc.errors())
        return _fail(f"invalid settings: {problems}")
    except ValueError as exc:
        return _fail(str(exc))
    try:
        backend = backend_from_config(cfg)
    except BackendError as exc:
        return _fail(str(exc))
    try:
        return serve(cfg, backend)
    except RuntimeError as exc:  # the address could not be bound; serve() closes the backend otherwise
        backend.close()
        return _fail(str(exc))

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

from agentic_exec.settings_cli import add_model_options, model_overrides
from services.action_server.backend import BackendError, known_backends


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
    )
    from services.action_server.server import ServerConfig

    add_model_options(parser, ServerConfig, skip=("backend_options",), flags={"grace_s": "--grace"})
    parser.add_argument(
        "--option",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="backend constructor option, repeatable; VALUE becomes int, float, bool (true/false) or string, "
        f"e.g. --option chunk_size=4 --option cameras=agentview:224x224; backends: {', '.join(known_backends())}",
    )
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
    try:
        cfg = ServerConfig(**model_overrides(args, ServerConfig), backend_options=parse_options(args.option))
    except ValidationError as exc:
        problems = "; ".join(f"{'.'.join(map(str, e['loc']))}: {e['msg']}" for e in exc.errors())
        return _fail(f"invalid settings: {problems}")
    except ValueError as exc:
        return _fail(str(exc))
    try:
        cfg.grpc_security()  # a public bind without a credential is refused before the backend loads
    except ValueError as exc:
        return _fail(str(exc))
    try:
        backend = backend_from_config(cfg)
    except BackendError as exc:
        return _fail(str(exc))
    try:
        return serve(cfg, backend)
    except (RuntimeError, ValueError) as exc:  # cannot bind, or bad TLS files; serve() closes the backend otherwise
        backend.close()
        return _fail(str(exc))

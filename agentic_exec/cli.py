"""`agentic-exec`: one command, a subcommand per role.

Each subcommand module exposes `add_parser(subparsers)` and `run(args) -> int`; modules are
imported on demand so `agentic-exec --help` stays fast and light.
"""

from __future__ import annotations

import argparse
import importlib
import logging
import sys

from agentic_exec import __version__

#: subcommand -> module holding its add_parser/run.
SUBCOMMANDS = {
    "serve": "services.action_server.cli",
    "rollout": "sim_worker.cli",
}


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="agentic-exec",
        description="Execution-time supervision for frozen robot-manipulation policies on LIBERO.",
    )
    parser.add_argument("--version", action="version", version=f"agentic-exec {__version__}")
    parser.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    subparsers = parser.add_subparsers(dest="command", metavar="COMMAND")
    for command, module in SUBCOMMANDS.items():
        sub = importlib.import_module(module).add_parser(subparsers)
        sub.set_defaults(_module=module)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.command is None:
        parser.print_help()
        return 2
    logging.basicConfig(
        level=logging.DEBUG if args.verbose else logging.INFO, format="%(asctime)s %(name)s %(levelname)s %(message)s"
    )
    return importlib.import_module(args._module).run(args)


if __name__ == "__main__":
    sys.exit(main())

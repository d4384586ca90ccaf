"""`agentic-exec`: the command-line entry, one subcommand per role.

Each role's module exposes `add_parser(subparsers)` and `run(args) -> int`; this file only
lists them. Those modules import their heavy dependencies inside `run`, so `--help` is fast.
"""

from __future__ import annotations

import argparse
import importlib
import signal
import sys
import threading

from agentic_exec import __version__

#: subcommand -> module with add_parser() and run().
COMMANDS = {
    "serve": "services.action_server.cli",
    "rollout": "sim_worker.cli",
    "supervise": "services.supervisor.cli",
    "collect-references": "sim_worker.collect",
    "record-demos": "sim_worker.record",
    "train-policy": "services.backends.diffusion.cli",
    "trainer": "trainer.cli",
    "train": "experiments.train_cli",
    "eval": "experiments.eval_cli",
    "report": "experiments.report_cli",
    "headroom": "experiments.headroom_cli",
    "worker": "sim_worker.worker_cli",
    "health": "services.health_probe",
    "up": "deploy.up",
}


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="agentic-exec",
        description="Make frozen robot-manipulation policies robust at execution time (LIBERO, gRPC services).",
        epilog="Run `agentic-exec COMMAND --help` for the options of a command.",
    )
    parser.add_argument("--version", action="version", version=f"%(prog)s {__version__}")
    subparsers = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for module_name in COMMANDS.values():
        importlib.import_module(module_name).add_parser(subparsers)
    return parser


def _exit_on_sigterm() -> None:
    """SIGTERM (`kill`, `docker stop`, a batch scheduler's time limit) ends a command as Ctrl-C
    does: its `finally` blocks run, so the processes it started are stopped instead of left
    running, and what it did is recorded (`eval` adds the run's wall time). Servers install
    their own handlers (graceful gRPC shutdown) over this one."""

    def stop(signum, frame):
        raise SystemExit(128 + signum)

    if threading.current_thread() is threading.main_thread():
        signal.signal(signal.SIGTERM, stop)


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    _exit_on_sigterm()
    return importlib.import_module(COMMANDS[args.command]).run(args)


if __name__ == "__main__":
    sys.exit(main())

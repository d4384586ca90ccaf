"""`agentic-exec up`: the deployment topology (deploy.topology) as local processes, no Docker.

Services start in the topology's order; each one with a probe must answer SERVING before the
services that depend on it start (compose's depends_on: service_healthy). A status line is
printed per service as its state changes (starting, healthy, running, exited, restarted,
stopped). A service that exits is started again, like compose's `restart: unless-stopped`, and
its peers reconnect on their own. Ctrl-C (or SIGTERM) stops everything -- workers first, then
the services they use -- and exits 0. Each service's log goes to <logs>/<service>.log.

The services bind 127.0.0.1, where no token is required; with API_TOKEN (or
AGENTIC_EXEC_API_TOKEN) set, every service requires it and every client sends it, as under
docker compose.

`--write-compose PATH` writes docker-compose.yml from the same topology instead;
`--check-compose PATH` exits 1 when the file differs from it.
"""

from __future__ import annotations

import argparse
import os
import signal
import socket
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

#: Restarts of one service before `up` gives up on it (and stops everything, exit 1).
MAX_RESTARTS = 5


def add_parser(subparsers) -> argparse.ArgumentParser:
    from agentic_exec.settings_cli import add_model_options
    from deploy.topology import TopologyConfig

    p = subparsers.add_parser(
        "up",
        help="run the whole deployment (action server, supervisor, trainer, workers) as local processes",
        description="Start the services of deploy/topology.py as local processes in dependency order, each "
        "after its dependencies answer their health probe; print a status line per service; restart a service "
        "that exits; Ctrl-C stops everything and exits 0. docker-compose.yml is generated from the same topology.",
    )
    add_model_options(p, TopologyConfig)
    p.add_argument("--write-compose", type=Path, metavar="PATH", help="write docker-compose.yml to PATH and exit")
    p.add_argument(
        "--write-stack", type=Path, metavar="PATH", help="write the Swarm stack file (docker stack deploy) and exit"
    )
    p.add_argument("--check-compose", type=Path, metavar="PATH", help="exit 1 when PATH differs from the topology")
    p.add_argument("--free-ports", action="store_true", help="use free ports instead of 50051-50053 and 8052")
    p.add_argument("--logs", type=Path, default=Path("runs/up"), help="directory of the services' logs")
    p.add_argument("--ready-timeout", type=float, default=180.0, help="seconds a service gets to become healthy")
    return p


@dataclass
class _Running:
    name: str
    command: tuple[str, ...]
    probe: tuple[str, ...] | None
    log: Path
    proc: subprocess.Popen | None = None
    restarts: int = 0


def _free_ports(names) -> dict[str, int]:
    socks = []
    try:
        for _ in names:
            s = socket.socket()
            s.bind(("127.0.0.1", 0))
            socks.append(s)
        return {name: s.getsockname()[1] for name, s in zip(names, socks, strict=True)}
    finally:
        for s in socks:
            s.close()


def _status(unit: _Running, state: str, detail: str = "") -> None:
    pid = unit.proc.pid if unit.proc is not None else "-"
    print(f"{unit.name:<14} {state:<10} pid {pid!s:<8} {detail}", flush=True)


def _spawn(unit: _Running) -> None:
    from agentic_exec.processes import ROOT
    from services.grpc_auth import TOKEN_ENV

    env = {**os.environ, "PYTHONPATH": os.pathsep.join(filter(None, [str(ROOT), os.environ.get("PYTHONPATH")]))}
    if os.environ.get("API_TOKEN") and not os.environ.get(TOKEN_ENV):
        env[TOKEN_ENV] = os.environ["API_TOKEN"]  # the deployment's token, as compose passes it
    log = unit.log.open("a")
    # A session of its own: Ctrl-C reaches `up` only, which stops the services in order.
    unit.proc = subprocess.Popen(
        [sys.executable, "-m", "agentic_exec.cli", *unit.command],
        stdout=log,
        stderr=subprocess.STDOUT,
        stdin=subprocess.DEVNULL,
        env=env,
        start_new_session=True,
    )
    log.close()


def _healthy(probe: tuple[str, ...]) -> bool:
    from agentic_exec.cli import build_parser
    from services.health_probe import check

    args = build_parser().parse_args(list(probe))
    return check(args.target, args.service, timeout_s=1.0) == "SERVING"


def _wait_healthy(unit: _Running, timeout_s: float) -> str | None:
    """None once healthy; else why not."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if unit.proc.poll() is not None:
            return f"exited with code {unit.proc.returncode} (log: {unit.log})"
        if _healthy(unit.probe):
            return None
        time.sleep(0.5)
    return f"not healthy within {timeout_s:.0f} s (log: {unit.log})"


class _Stop(BaseException):
    pass


def _stop_all(units: list[_Running]) -> None:
    """Workers first, then the services in reverse start order: SIGTERM (they drain), then SIGKILL."""
    for unit in reversed(units):
        if unit.proc is not None and unit.proc.poll() is None:
            unit.proc.terminate()
            try:
                unit.proc.wait(timeout=30)
            except subprocess.TimeoutExpired:
                unit.proc.kill()
                unit.proc.wait()
            _status(unit, "stopped", f"code {unit.proc.returncode}")


def run_up(cfg, placement, logs: Path, ready_timeout_s: float) -> int:
    from deploy.topology import services

    logs.mkdir(parents=True, exist_ok=True)
    units: list[_Running] = []
    for svc in services(cfg, placement):
        copies = cfg.workers if svc.replicated else 1
        for i in range(copies):
            name = f"{svc.name}-{i + 1}" if svc.replicated else svc.name
            units.append(_Running(name, svc.command, svc.probe, logs / f"{name}.log"))

    def on_signal(signum, _frame):
        raise _Stop()

    previous = {sig: signal.signal(sig, on_signal) for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        for unit in units:
            _spawn(unit)
            _status(unit, "starting", " ".join(unit.command[:1]) + f"  log {unit.log}")
            if unit.probe is not None:
                problem = _wait_healthy(unit, ready_timeout_s)
                if problem is not None:
                    _status(unit, "failed", problem)
                    _stop_all(units)
                    return 1
                _status(unit, "healthy", unit.probe[1])
            else:
                _status(unit, "running")
        print("all services up; Ctrl-C stops them", flush=True)
        while True:
            time.sleep(1.0)
            for unit in units:
                if unit.proc.poll() is None:
                    continue
                _status(unit, "exited", f"code {unit.proc.returncode}")
                if unit.restarts >= MAX_RESTARTS:
                    _status(unit, "failed", f"restarted {MAX_RESTARTS} times (log: {unit.log})")
                    _stop_all(units)
                    return 1
                unit.restarts += 1
                _spawn(unit)
                _status(unit, "restarted", f"#{unit.restarts}")
    except _Stop:
        for sig in previous:  # a second Ctrl-C while stopping ends `up` at once
            signal.signal(sig, signal.SIG_DFL)
        print("stopping", flush=True)
        _stop_all(units)
        return 0
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)


def run(args: argparse.Namespace) -> int:
    from pydantic import ValidationError

    from agentic_exec.settings_cli import describe_validation_error, model_overrides
    from deploy.topology import Placement, TopologyConfig, compose_dict, compose_yaml

    try:
        cfg = TopologyConfig(**model_overrides(args, TopologyConfig))
        if cfg.training:  # the critic's input size, written into the trainer's command (unless given)
            cfg = cfg.replace(privileged_dim=cfg.critic_dim())
    except ValidationError as exc:
        print(f"agentic-exec up: error: {describe_validation_error(exc)}", file=sys.stderr)
        return 2
    except ValueError as exc:  # e.g. a bad task selection
        print(f"agentic-exec up: error: {exc}", file=sys.stderr)
        return 2
    if args.write_compose is not None:
        args.write_compose.write_text(compose_yaml(cfg))
        print(f"wrote {args.write_compose}")
        return 0
    if args.write_stack is not None:
        args.write_stack.write_text(compose_yaml(cfg, stack=True))
        print(f"wrote {args.write_stack}")
        return 0
    if args.check_compose is not None:
        import yaml

        try:
            found = yaml.safe_load(args.check_compose.read_text())
        except (OSError, yaml.YAMLError) as exc:
            print(f"agentic-exec up: error: cannot read {args.check_compose}: {exc}", file=sys.stderr)
            return 2
        if found != compose_dict(cfg):
            print(f"{args.check_compose} differs from deploy/topology.py; regenerate it with --write-compose")
            return 1
        print(f"{args.check_compose} matches the topology")
        return 0
    placement = Placement()
    if args.free_ports:
        placement = Placement(ports=_free_ports(list(placement.ports)))
    return run_up(cfg, placement, args.logs, args.ready_timeout)

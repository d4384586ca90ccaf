"""The services a command needs, started in this process unless the user gave
running ones: an action server for the frozen policy and, for supervised runs, a supervisor.

    with local_services(backend="scripted", supervisor="threshold") as endpoints:
        ... endpoints.policy_server, endpoints.supervisor_server ...

`rollout`, `collect-references` and `train` use it; `up` and docker compose run the same
services as separate processes.
"""

from __future__ import annotations

import contextlib
import logging
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

from agentic_exec.logs import NOTICE

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class Endpoints:
    policy_server: str
    supervisor_server: str | None = None
    #: URL of the supervisor's REST API and live page, when started here.
    supervisor_rest: str | None = None


@contextlib.contextmanager
def local_services(
    *,
    policy_server: str | None = None,
    backend: str = "scripted",
    backend_options: dict | None = None,
    supervisor: str | None = None,
    supervisor_server: str | None = None,
    references_dir: Path | None = None,
    trainer: str | None = None,
    recovery: dict | None = None,
) -> Iterator[Endpoints]:
    """Start what is missing: an action server over `backend` unless `policy_server`; a
    supervisor with agentic policy `supervisor` unless `supervisor_server` (none when both are
    None), with `recovery`'s RecoveryConfig fields. Everything started here is stopped on exit."""
    with contextlib.ExitStack() as stack:
        if policy_server is None:
            from services.action_server.server import ServerConfig, start_server

            server = start_server(ServerConfig(port=0, backend=backend, backend_options=backend_options or {}))
            stack.callback(server.stop)
            policy_server = f"127.0.0.1:{server.port}"
        rest = None
        if supervisor is not None and supervisor_server is None:
            from services.supervisor.server import SupervisorSettings, start_supervisor

            running = start_supervisor(
                SupervisorSettings(
                    port=0,
                    rest_port=0,
                    policy=supervisor,
                    references_dir=references_dir,
                    trainer=trainer,
                    recovery=recovery or {},
                )
            )
            stack.callback(running.stop)
            supervisor_server, rest = f"127.0.0.1:{running.port}", running.rest.url
            log.info("supervisor (%s) live page: %s/", supervisor, rest, extra=NOTICE)
        yield Endpoints(policy_server, supervisor_server, rest)

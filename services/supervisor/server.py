"""Start and run the supervisor: bound server, health, reflection, graceful stop.

Settings: `services.supervisor.settings.SupervisorSettings` (re-exported here), e.g.
`SupervisorSettings.from_env(**overrides)`.
`start_supervisor(settings)` returns a RunningSupervisor with the port actually bound (tests
pass port 0), its session registry and policy holder; `serve(settings)` blocks until SIGTERM /
SIGINT, reports NOT_SERVING, and lets open streams finish for `grace_s`.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from typing import Any

import grpc
from grpc_health.v1 import health

from agentic_exec.method.by_name import make_policy
from agentic_exec.method.policies import PolicyHolder
from agentic_exec.v1 import supervisor_pb2_grpc
from services.grpc_serving import (
    GrpcSecurity,
    add_standard_services,
    bind,
    format_address,
    new_server,
    run_until_signal,
)
from services.supervisor.servicer import SERVICE_NAME, SupervisorServicer
from services.supervisor.sessions import SessionRegistry
from services.supervisor.settings import SupervisorSettings

__all__ = ["RunningSupervisor", "SupervisorSettings", "serve", "start_supervisor"]

log = logging.getLogger(__name__)


@dataclass
class RunningSupervisor:
    """A started supervisor. `port` is the port bound; `stop()` is graceful and idempotent."""

    server: grpc.Server
    port: int
    settings: SupervisorSettings
    registry: SessionRegistry
    holder: PolicyHolder
    servicer: SupervisorServicer
    health: health.HealthServicer
    #: The REST API (None when settings.rest_port is None).
    rest: Any = None
    #: The link to the trainer (None when settings.trainer is None).
    trainer_link: Any = None
    #: TLS and token of the gRPC server; `security.refused()` counts the calls refused for their token.
    security: GrpcSecurity | None = None
    _stopped: bool = field(default=False, repr=False)

    @property
    def address(self) -> str:
        return format_address(self.settings.host, self.port)

    def stop(self, grace_s: float | None = None) -> None:
        """Report NOT_SERVING, stop accepting streams, let open ones finish for `grace_s`
        (default settings.grace_s); streams still open then are cancelled (their sessions close)."""
        if self._stopped:
            return
        self._stopped = True
        self.health.enter_graceful_shutdown()
        self.server.stop(self.settings.grace_s if grace_s is None else grace_s).wait()
        if self.trainer_link is not None:
            self.trainer_link.close()
        if self.rest is not None:
            self.rest.stop()
        log.info("supervisor on %s stopped", self.address)


def start_supervisor(settings: SupervisorSettings, holder: PolicyHolder | None = None) -> RunningSupervisor:
    """Build, bind and start a supervisor with `holder` (default: settings.policy made here).

    Registers the Supervisor, the standard grpc.health.v1 service (SERVING for "" and for
    "agentic_exec.v1.Supervisor") and server reflection. Raises RuntimeError when the address
    cannot be bound, ValueError / CheckpointError for a bad policy, ValueError when it would bind
    beyond loopback without a credential (`TlsServerSettings.grpc_security`)."""
    security = settings.grpc_security()  # before anything starts: a refusal leaves nothing behind
    import torch  # already imported by the policies module; here only to set its threads

    torch.set_num_threads(settings.torch_threads)
    session_config = settings.session_config()
    expect = {
        "obs_dim": session_config.obs_dim,
        "decision_interval": settings.decision_interval,
        "history_length": settings.history_length,
    }
    if holder is None:
        holder = PolicyHolder(make_policy(settings.policy, threshold=settings.threshold_config(), **expect), **expect)
    registry = SessionRegistry(session_config, holder, max_finished=settings.max_finished)
    link = None
    if settings.trainer is not None:
        from services.supervisor.trainer_link import TrainerLink

        link = TrainerLink(settings.trainer, holder, timeout_s=10.0, expect=expect)
        if not link.wait_first_policy(settings.trainer_wait_s):
            link.close()
            raise RuntimeError(f"no policy from trainer {settings.trainer} within {settings.trainer_wait_s} s")
        registry.episode_sink = link.submit
    servicer = SupervisorServicer(registry)
    server = new_server(settings.max_workers, settings.max_message_bytes, security)
    supervisor_pb2_grpc.add_SupervisorServicer_to_server(servicer, server)
    health_servicer = add_standard_services(server, SERVICE_NAME)
    try:
        port = bind(server, settings.host, settings.port, security.credentials)
        server.start()
        running = RunningSupervisor(
            server, port, settings, registry, holder, servicer, health_servicer, trainer_link=link, security=security
        )
        if settings.rest_port is not None:
            from services.supervisor.rest import start_rest_server

            running.rest = start_rest_server(
                settings, registry, holder, ready=lambda: not running._stopped, grpc_refused=security.refused
            )
            log.info("supervisor REST API on %s", running.rest.url)
    except BaseException:  # nothing started here may outlive a failed start: the trainer link's threads too
        server.stop(0)
        if link is not None:
            link.close()
        raise
    log.info(
        "supervisor listening on %s (policy=%s version=%d K=%d L=%d references=%s)",
        running.address,
        holder.name,
        holder.version,
        settings.decision_interval,
        settings.history_length,
        settings.references_dir or "none",
    )
    return running


def serve(settings: SupervisorSettings) -> int:
    """Run a supervisor until SIGTERM or SIGINT, then stop it gracefully; returns the exit code (0).

    Must be called from the main thread (signal handlers are installed there)."""
    running = start_supervisor(settings)
    return run_until_signal(running.stop, settings.grace_s)

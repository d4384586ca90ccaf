"""Start and run the ActionServer: config, bound server, health, reflection, graceful stop.

`start_server(cfg)` returns a RunningServer with the port actually bound (tests pass port 0);
`serve(cfg)` is the blocking process entry: it runs until SIGTERM/SIGINT, then reports
NOT_SERVING on the health service, drains in-flight calls for `grace_s` and closes the backend.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from typing import Any

import grpc
from grpc_health.v1 import health
from pydantic import Field

from agentic_exec.v1 import action_server_pb2_grpc
from services.action_server.backend import BackendError, PolicyBackend, create_backend
from services.action_server.batcher import Batcher
from services.action_server.servicer import SERVICE_NAME, ActionServerServicer
from services.grpc_serving import (
    DEFAULT_MAX_MESSAGE_BYTES,
    GrpcSecurity,
    Host,
    TlsServerSettings,
    add_standard_services,
    bind,
    format_address,
    new_server,
    run_until_signal,
    server_options,
)

log = logging.getLogger(__name__)


class ServerConfig(TlsServerSettings):
    """Settings of one action server, validated on construction (pydantic; unknown keys refused)."""

    host: Host = "127.0.0.1"
    """Interface to bind; the default keeps the server private to this machine."""
    port: int = Field(default=50051, ge=0, le=65535)
    """TCP port; 0 binds a free one (RunningServer.port says which)."""
    backend: str = Field(min_length=1)
    """Backend name in the registry (services.action_server.backend.known_backends()); no default, so a deployment
    never falls back to the test backend by accident."""
    backend_options: dict[str, Any] = Field(default_factory=dict)
    """Keyword options passed to the backend's constructor."""
    max_workers: int = Field(default=64, ge=1, le=1024)
    """Threads serving calls; each open InferStream holds one for its lifetime, and every worker (RemoteBackend)
    keeps one open: at least the number of workers plus a few for Reset and health checks."""
    max_message_bytes: int = Field(default=DEFAULT_MAX_MESSAGE_BYTES, ge=1024 * 1024)
    """Largest message accepted or sent, bytes."""
    grace_s: float = Field(default=5.0, ge=0.0)
    """Seconds in-flight calls get to finish on shutdown before they are cancelled."""
    max_episodes: int = Field(default=4096, ge=1)
    """Episodes remembered between Reset and Infer (least recently used evicted first)."""
    max_batch: int = Field(default=0, ge=0, le=1024)
    """Infer requests (from any streams and unary calls) answered by one batched backend call; 1: no batching,
    each call alone; 0: the backend's own choice (8 for the Diffusion Policy, 1 for backends without a batched
    path: the scripted expert, the adapters)."""
    batch_wait_ms: float = Field(default=2.0, ge=0.0, le=1000.0)
    """Longest a batch waits for more requests after its first, milliseconds (it closes earlier once full, or
    once every open stream has a request in it)."""

    def grpc_options(self) -> list[tuple[str, int]]:
        return server_options(self.max_message_bytes)

    def batch_size(self, backend: PolicyBackend) -> int:
        """The batch size to serve `backend` with: max_batch, or for 0 the backend's own."""
        return self.max_batch or max(1, int(getattr(backend, "max_batch", 1)))


def backend_from_config(cfg: ServerConfig) -> PolicyBackend:
    """Create cfg.backend with cfg.backend_options; raises BackendError for an unknown name or
    options the backend rejects (a misspelt keyword included), so callers can report one error."""
    try:
        return create_backend(cfg.backend, **cfg.backend_options)
    except BackendError:
        raise
    except (TypeError, ValueError) as exc:
        raise BackendError(f"backend {cfg.backend!r} rejected options {cfg.backend_options}: {exc}") from exc


@dataclass
class RunningServer:
    """A started server. `port` is the port bound; `stop()` is graceful and idempotent."""

    server: grpc.Server
    port: int
    config: ServerConfig
    backend: PolicyBackend
    servicer: ActionServerServicer
    health: health.HealthServicer
    #: TLS and token of the server; `security.refused()` counts the calls refused for their token.
    security: GrpcSecurity | None = None
    batcher: Batcher | None = None
    _stopped: bool = field(default=False, repr=False)

    @property
    def address(self) -> str:
        return format_address(self.config.host, self.port)

    def stop(self, grace_s: float | None = None) -> None:
        """Report NOT_SERVING, stop accepting calls, let in-flight ones finish for `grace_s`
        (default cfg.grace_s), then close the backend."""
        if self._stopped:
            return
        self._stopped = True
        # Health first, so load balancers and wait_ready() stop sending work here.
        self.health.enter_graceful_shutdown()
        self.server.stop(self.config.grace_s if grace_s is None else grace_s).wait()
        if self.batcher is not None:
            self.batcher.close()
            stats = self.batcher.stats
            log.info(
                "batching: %d requests in %d batches (mean %.2f), %d expired, %d dropped",
                stats.requests,
                stats.batches,
                stats.requests / max(stats.batches, 1),
                stats.expired,
                stats.dropped,
            )
        try:
            self.backend.close()
        except Exception:
            log.exception("backend.close failed")
        log.info("action server on %s stopped", self.address)


def start_server(cfg: ServerConfig, backend: PolicyBackend | None = None) -> RunningServer:
    """Build, bind and start a server for `backend` (default: created from cfg).

    Registers the ActionServer, the standard grpc.health.v1 service (SERVING for "" and for
    "agentic_exec.v1.ActionServer") and server reflection. Raises RuntimeError when the
    address cannot be bound, BackendError when the backend cannot be created, ValueError when it
    would bind beyond loopback without a credential (`TlsServerSettings.grpc_security`).
    """
    security = cfg.grpc_security()  # before anything starts: a refusal leaves nothing behind
    owns_backend = backend is None
    backend = backend_from_config(cfg) if backend is None else backend
    batch_size, batcher = cfg.batch_size(backend), None
    try:
        if batch_size > 1:
            batcher = Batcher(backend, batch_size, cfg.batch_wait_ms / 1000.0)
        servicer = ActionServerServicer(backend, max_episodes=cfg.max_episodes, batcher=batcher)
        server = new_server(cfg.max_workers, cfg.max_message_bytes, security)
        action_server_pb2_grpc.add_ActionServerServicer_to_server(servicer, server)
        health_servicer = add_standard_services(server, SERVICE_NAME)
        port = bind(server, cfg.host, cfg.port, security.credentials)
        server.start()
    except BaseException:
        if batcher is not None:
            batcher.close()
        if owns_backend:
            backend.close()
        raise
    running = RunningServer(server, port, cfg, backend, servicer, health_servicer, security=security, batcher=batcher)
    meta = servicer.meta
    log.info(
        "action server listening on %s (backend=%s version=%s cameras=%s batching=%s%s)",
        running.address,
        meta.backend,
        meta.version,
        ",".join(meta.cameras) or "none",
        f"up to {batch_size}, wait {cfg.batch_wait_ms:g} ms" if batcher else "off",
        ", token required" if security.token else "",
    )
    return running


def serve(cfg: ServerConfig, backend: PolicyBackend | None = None) -> int:
    """Run a server until SIGTERM or SIGINT, then stop it gracefully; returns the exit code (0).

    Must be called from the main thread (signal handlers are installed there).
    """
    running = start_server(cfg, backend)
    return run_until_signal(running.stop, cfg.grace_s)

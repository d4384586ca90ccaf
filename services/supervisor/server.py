"""Start and run the supervisor: settings, bound server, health, reflection, graceful stop.

`SupervisorSettings` is the one place that reads environment variables (prefix
`AGENTIC_EXEC_SUPERVISOR_`, for docker compose): `SupervisorSettings.from_env(**overrides)`.
`start_supervisor(settings)` returns a RunningSupervisor with the port actually bound (tests
pass port 0), its session registry and policy holder; `serve(settings)` blocks until SIGTERM /
SIGINT, reports NOT_SERVING, and lets open streams finish for `grace_s`.
"""

from __future__ import annotations

import json
import logging
import os
from collections.abc import Mapping
from concurrent import futures
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import grpc
from grpc_health.v1 import health
from pydantic import Field, SecretStr, model_validator

from agentic_exec.config import Config
from agentic_exec.method.policies import PolicyHolder, ThresholdConfig, make_policy
from agentic_exec.method.quality import QualityConfig
from agentic_exec.method.recovery import RecoveryConfig
from agentic_exec.v1 import supervisor_pb2_grpc
from services.grpc_serving import (
    DEFAULT_MAX_MESSAGE_BYTES,
    Host,
    add_standard_services,
    bind,
    format_address,
    run_until_signal,
    server_options,
)
from services.supervisor.servicer import SERVICE_NAME, SupervisorServicer
from services.supervisor.session import SessionConfig
from services.supervisor.sessions import SessionRegistry

log = logging.getLogger(__name__)

ENV_PREFIX = "AGENTIC_EXEC_SUPERVISOR_"
DEFAULT_PORT = 50052


class SupervisorSettings(Config):
    """Settings of one supervisor, validated on construction (pydantic; unknown keys refused).

    From the environment: AGENTIC_EXEC_SUPERVISOR_<FIELD> (upper case), e.g. ..._PORT=50052,
    ..._POLICY=/ckpt/policy.safetensors; the dict fields take JSON, e.g. ..._QUALITY='{"lam": 0.6}'."""

    host: Host = "127.0.0.1"
    """Interface to bind; the default keeps the supervisor private to this machine."""
    port: int = Field(default=DEFAULT_PORT, ge=0, le=65535)
    """gRPC port; 0 binds a free one (RunningSupervisor.port says which)."""
    policy: str = Field(default="always-execute", min_length=1)
    """Agentic policy: "always-execute" (supervision that never intervenes), "threshold" (a hand-tuned rule on
    q_agg) or the path of a learned policy checkpoint (.safetensors)."""
    references_dir: Path | None = None
    """Directory of reference libraries; None: q_global stays 1 for every task."""
    decision_interval: int = Field(default=5, ge=1, le=1000)
    """K: a decision after every K-th nominal step."""
    history_length: int = Field(default=20, ge=1, le=1000)
    """L: nominal steps in the actor observation."""
    quality: dict[str, Any] = Field(default_factory=dict)
    """QualityConfig fields to override (agentic_exec/method/features.py, docs/quality.md)."""
    c_without_library: float = Field(default=0.5, gt=0)
    """c used for tasks without a reference library (SessionConfig.c_without_library)."""
    recovery: dict[str, Any] = Field(default_factory=dict)
    """RecoveryConfig fields to override (retry_horizon M, repair_horizon N, repair_fallback)."""
    threshold: dict[str, Any] = Field(default_factory=dict)
    """ThresholdConfig fields to override, for policy "threshold"."""
    max_workers: int = Field(default=64, ge=1, le=4096)
    """Threads serving calls; each open Supervise stream holds one for its episode's lifetime, so this bounds the
    concurrent episodes (a stream beyond it waits for a free thread)."""
    max_finished: int = Field(default=256, ge=0)
    """Finished sessions kept for inspection."""
    torch_threads: int = Field(default=1, ge=1)
    """Torch intra-op threads; 1 is fastest for a batch-1 MLP and does not fight the gRPC threads."""
    grace_s: float = Field(default=5.0, ge=0.0)
    """Seconds open streams get to finish on shutdown before they are cancelled."""
    max_message_bytes: int = Field(default=DEFAULT_MAX_MESSAGE_BYTES, ge=1024 * 1024)
    """Largest message accepted or sent, bytes (as the action server)."""
    rest_port: int | None = Field(default=8052, ge=0, le=65535)
    """Port of the REST API (people and tools); 0 picks a free one; None: no REST API."""
    api_token: SecretStr | None = None
    """Bearer token the REST API requires for changes (checkpoint loading); None: none required."""
    trainer: str | None = None
    """HOST:PORT of a trainer: finished training (explore) episodes go to it, and its newest policy versions are
    swapped in as they are published. None: no trainer."""
    trainer_wait_s: float = Field(default=60.0, gt=0)
    """Seconds to wait at start for the trainer's current policy."""

    @model_validator(mode="after")
    def _sub_configs_valid(self) -> SupervisorSettings:
        self.session_config(), self.threshold_config()  # raise ValueError naming the bad field
        return self

    @classmethod
    def from_env(cls, environ: Mapping[str, str] | None = None, **overrides: Any) -> SupervisorSettings:
        """Settings from AGENTIC_EXEC_SUPERVISOR_* variables, then `overrides` (None values are
        ignored, so a CLI can pass every option). An unknown variable with the prefix is an error:
        a misspelt setting must not be silently ignored."""
        environ = os.environ if environ is None else environ
        values: dict[str, Any] = {}
        for key, raw in environ.items():
            if not key.startswith(ENV_PREFIX):
                continue
            name = key[len(ENV_PREFIX) :].lower()
            if name not in cls.model_fields:
                known = ", ".join(ENV_PREFIX + f.upper() for f in cls.model_fields)
                raise ValueError(f"unknown setting {key}; known: {known}")
            if name in ("quality", "recovery", "threshold"):
                try:
                    raw = json.loads(raw)
                except json.JSONDecodeError as exc:
                    raise ValueError(f"{key} must be a JSON object: {exc}") from exc
            elif name in ("references_dir", "rest_port", "api_token", "trainer") and raw.strip().lower() in (
                "",
                "none",
            ):
                raw = None
            values[name] = raw
        values.update({k: v for k, v in overrides.items() if v is not None})
        return cls(**values)

    def threshold_config(self) -> ThresholdConfig:
        """The rule's constants: its q_agg weighs the scores as rollback target selection does
        (QualityConfig.lam) unless `threshold` says otherwise."""
        return ThresholdConfig(**{"lam": self.session_config().quality.lam, **self.threshold})

    def session_config(self) -> SessionConfig:
        return SessionConfig(
            decision_interval=self.decision_interval,
            history_length=self.history_length,
            quality=QualityConfig.from_dict(self.quality),
            c_without_library=self.c_without_library,
            recovery=RecoveryConfig(**self.recovery),
            references_dir=self.references_dir,
        )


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
    cannot be bound, ValueError / CheckpointError for a bad policy."""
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
    server = grpc.server(
        futures.ThreadPoolExecutor(max_workers=settings.max_workers), options=server_options(settings.max_message_bytes)
    )
    supervisor_pb2_grpc.add_SupervisorServicer_to_server(servicer, server)
    health_servicer = add_standard_services(server, SERVICE_NAME)
    port = bind(server, settings.host, settings.port)
    server.start()
    running = RunningSupervisor(server, port, settings, registry, holder, servicer, health_servicer, trainer_link=link)
    if settings.rest_port is not None:
        from services.supervisor.rest import start_rest_server

        try:
            running.rest = start_rest_server(settings, registry, holder, ready=lambda: not running._stopped)
        except Exception:
            server.stop(0)
            raise
        log.info("supervisor REST API on %s", running.rest.url)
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

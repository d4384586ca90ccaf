"""Settings of one supervisor, validated on construction; the one place that reads the
supervisor's environment variables (prefix AGENTIC_EXEC_SUPERVISOR_, for docker compose).

Importing this module does not import torch or gRPC (the CLI builds its options from it); the
method's configs are imported where they are built.
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any

from pydantic import Field, SecretStr, model_validator

from agentic_exec.contract import ALWAYS_EXECUTE, DECISION_INTERVAL, HISTORY_LENGTH
from services.grpc_auth import TOKEN_ENV, deployment_token
from services.grpc_serving import DEFAULT_MAX_MESSAGE_BYTES, Host, TlsServerSettings, is_loopback

ENV_PREFIX = "AGENTIC_EXEC_SUPERVISOR_"
DEFAULT_PORT = 50052


class SupervisorSettings(TlsServerSettings):
    """Settings of one supervisor, validated on construction (pydantic; unknown keys refused).

    From the environment: AGENTIC_EXEC_SUPERVISOR_<FIELD> (upper case), e.g. ..._PORT=50052,
    ..._POLICY=/ckpt/policy.safetensors; the dict fields take JSON, e.g. ..._QUALITY='{"lam": 0.6}'."""

    host: Host = "127.0.0.1"
    """Interface to bind; the default keeps the supervisor private to this machine."""
    port: int = Field(default=DEFAULT_PORT, ge=0, le=65535)
    """gRPC port; 0 binds a free one (RunningSupervisor.port says which)."""
    policy: str = Field(default=ALWAYS_EXECUTE, min_length=1)
    """Agentic policy: "always-execute" (supervision that never intervenes), "threshold" (a hand-tuned rule on
    q_agg), the path of a learned policy checkpoint (.safetensors), or "oracle" (a diagnostic on privileged
    simulator facts that no deployment has, docs/oracle.md)."""
    references_dir: Path | None = None
    """Directory of reference libraries; None: q_global stays 1 for every task."""
    decision_interval: int = Field(default=DECISION_INTERVAL, ge=1, le=1000)
    """K: a decision after every K-th nominal step."""
    history_length: int = Field(default=HISTORY_LENGTH, ge=1, le=1000)
    """L: nominal steps in the actor observation."""
    quality: dict[str, Any] = Field(default_factory=dict)
    """QualityConfig fields to override (agentic_exec/method/features.py, docs/quality.md)."""
    c_without_library: float = Field(default=0.5, gt=0)
    """c used for tasks without a reference library (SessionConfig.c_without_library)."""
    recovery: dict[str, Any] = Field(default_factory=dict)
    """RecoveryConfig fields to override (retry_horizon M, repair_horizon N, repair_fallback, gripper: "open" or
    "as-before", the gripper during a rollback)."""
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
    """Bearer token the REST API requires for changes (checkpoint loading); None: the deployment's
    AGENTIC_EXEC_API_TOKEN, else none required, allowed only while the supervisor binds a loopback address. Set it
    through the environment (AGENTIC_EXEC_API_TOKEN, or AGENTIC_EXEC_SUPERVISOR_API_TOKEN for the REST API alone),
    never on a command line."""
    checkpoint_dir: Path | None = None
    """The only directory POST /v1/policy/checkpoint loads from (a relative path in a request is relative to it);
    None: the REST API loads no checkpoint."""

    trainer: str | None = None
    """HOST:PORT of a trainer: finished training (explore) episodes go to it, and its newest policy versions are
    swapped in as they are published. None: no trainer."""
    trainer_wait_s: float = Field(default=60.0, gt=0)
    """Seconds to wait at start for the trainer's current policy."""

    def check(self) -> list[str]:
        token = self.api_token.get_secret_value() if self.api_token is not None else ""
        if self.rest_port is not None and not token and not is_loopback(self.host):
            return [
                f"host {self.host} is reachable beyond this machine, so the REST API needs api_token: set "
                f"{TOKEN_ENV} (or {ENV_PREFIX}API_TOKEN for the REST API alone; or bind 127.0.0.1, or serve no "
                "REST API)"
            ]
        return []

    @model_validator(mode="after")
    def _sub_configs_valid(self) -> SupervisorSettings:
        self.session_config(), self.threshold_config()  # raise ValueError naming the bad field
        return self

    @classmethod
    def from_env(
        cls, environ: Mapping[str, str] | None = None, *, no_rest: bool = False, **overrides: Any
    ) -> SupervisorSettings:
        """Settings from AGENTIC_EXEC_SUPERVISOR_* variables (api_token, unless set, from
        AGENTIC_EXEC_API_TOKEN), then `overrides` (None values are ignored, so a CLI can pass every
        option); `no_rest` turns the REST API off. An unknown
        variable with the prefix is an error: a misspelt setting must not be silently ignored."""
        values = cls.values_from_env(ENV_PREFIX, environ)
        if values.get("api_token") is None and (token := deployment_token(environ)):
            values["api_token"] = token  # one token for the deployment, the REST API's too
        values.update({k: v for k, v in overrides.items() if v is not None})
        if no_rest:
            values["rest_port"] = None
        return cls(**values)

    def threshold_config(self):
        """The rule's ThresholdConfig: its q_agg weighs the scores as rollback target selection
        does (QualityConfig.lam) unless `threshold` says otherwise."""
        from agentic_exec.method.policies import ThresholdConfig

        return ThresholdConfig(**{"lam": self.session_config().quality.lam, **self.threshold})

    def session_config(self):
        """The SessionConfig every session of this supervisor uses."""
        from agentic_exec.method.quality import QualityConfig
        from agentic_exec.method.recovery import RecoveryConfig
        from agentic_exec.method.session import SessionConfig

        return SessionConfig(
            decision_interval=self.decision_interval,
            history_length=self.history_length,
            quality=QualityConfig.from_dict(self.quality),
            c_without_library=self.c_without_library,
            recovery=RecoveryConfig(**self.recovery),
            references_dir=self.references_dir,
        )

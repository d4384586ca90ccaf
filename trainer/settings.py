"""Settings of the trainer service, validated on construction (pydantic; unknown keys refused).

From the environment: AGENTIC_EXEC_TRAINER_<FIELD> (upper case), e.g. ..._PORT=50053; the dict
fields take JSON. The CLI (`agentic-exec trainer`) derives its options and help from the fields.
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any

from pydantic import Field, model_validator

from agentic_exec.contract import DECISION_INTERVAL, HIDDEN_SIZES, HISTORY_LENGTH
from agentic_exec.method.rewards import TimeoutRule
from services.grpc_serving import DEFAULT_MAX_MESSAGE_BYTES, Host, TlsServerSettings

ENV_PREFIX = "AGENTIC_EXEC_TRAINER_"
DEFAULT_PORT = 50053


class TrainerSettings(TlsServerSettings):
    """One trainer: where it listens, what it trains, how it checkpoints."""

    host: Host = "127.0.0.1"
    """Interface to bind; the default keeps the trainer private to this machine."""
    port: int = Field(default=DEFAULT_PORT, ge=0, le=65535)
    """gRPC port; 0 binds a free one."""
    checkpoint_dir: Path = Path("checkpoints")
    """Checkpoints (v<version>/); a trainer started on a directory with one resumes from the newest."""
    keep_checkpoints: int = Field(default=3, ge=1)
    """Newest checkpoints kept."""
    max_lag: int = Field(default=2, ge=0)
    """Episodes with a decision more than this many policy versions behind are dropped."""
    history_length: int = Field(default=HISTORY_LENGTH, ge=1)
    """L of the actor observation (must match the supervisors')."""
    decision_interval: int = Field(default=DECISION_INTERVAL, ge=1)
    """K (must match the supervisors')."""
    privileged_dim: int = Field(default=0, ge=0)
    """Size of the critic's privileged input (0: the critic sees the actor observation only)."""
    hidden: tuple[int, ...] = HIDDEN_SIZES
    """Hidden layer sizes of actor and critic."""
    ppo: dict[str, Any] = Field(default_factory=dict)
    """PPOConfig overrides (agentic_exec/method/ppo.py, docs/training.md), e.g. {"batch_decisions": 512}."""
    rewards: dict[str, Any] = Field(default_factory=dict)
    """RewardConfig overrides (tests and ablations only)."""
    timeout: TimeoutRule = "bootstrap"
    """A budget timeout is truncation (bootstrap from the critic's value of the final state) or a terminal failure;
    the trainer alone decides it (supervisors send how an episode ended, never rewards)."""
    seed: int = 0
    """Seed of the initial weights and the minibatch order."""
    log_dir: Path | None = None
    """TensorBoard event files; None: no TensorBoard logs."""
    task_id: str = ""
    """The tasks this policy is for (one agentic policy for one or several tasks), recorded in checkpoints:
    "<suite>/<tasks>" (tasks as --tasks takes them, e.g. libero_spatial/0 or libero_spatial/0-9); an episode of
    another task is refused. "": episodes of any task are taken."""
    max_episode_decisions: int = Field(default=4096, ge=1)
    """Decisions an episode may hold; a longer one is refused as malformed (a LIBERO episode holds at most a few
    hundred)."""
    max_message_bytes: int = Field(default=DEFAULT_MAX_MESSAGE_BYTES, ge=1024 * 1024)
    """Largest message accepted or sent, bytes (a policy checkpoint goes out in one message)."""
    max_workers: int = Field(default=16, ge=2)
    """Threads serving calls (each policy watcher holds one)."""
    grace_s: float = Field(default=2.0, ge=0.0)
    """Seconds in-flight calls get on shutdown."""

    @model_validator(mode="after")
    def _sub_configs_valid(self) -> TrainerSettings:
        self.ppo_config(), self.reward_config(), self.network_config()  # raise ValueError naming the field
        return self

    # The method's configs are imported here, not at the top: `agentic-exec --help` builds the CLI
    # from this model and must not import torch.
    def ppo_config(self):
        from agentic_exec.method.ppo import PPOConfig

        return PPOConfig(**self.ppo)

    def reward_config(self):
        from agentic_exec.method.rewards import RewardConfig

        return RewardConfig(**self.rewards)

    def network_config(self):
        from agentic_exec.contract import ROW_DIM
        from agentic_exec.method.network import NetworkConfig

        return NetworkConfig(
            obs_dim=self.history_length * ROW_DIM,
            privileged_dim=self.privileged_dim,
            actor_hidden=self.hidden,
            critic_hidden=self.hidden,
        )

    @classmethod
    def from_env(cls, environ: Mapping[str, str] | None = None, **overrides: Any) -> TrainerSettings:
        """Settings from AGENTIC_EXEC_TRAINER_* variables, then `overrides` (None values ignored).
        An unknown variable with the prefix is an error."""
        values = cls.values_from_env(ENV_PREFIX, environ)
        values.update({k: v for k, v in overrides.items() if v is not None})
        return cls(**values)

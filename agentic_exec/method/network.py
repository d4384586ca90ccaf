"""The learned agentic policy's network and its checkpoint file (docs/method.md, Agentic policy).

`ActorCritic`: torch MLPs; the actor maps the actor observation to a categorical over the 4
execution modes, the critic maps it (plus an optional privileged vector, training only) to a
value. Both inputs pass through a `RunningNormalizer` first (agentic_exec/method/normalization.py)
whose statistics are buffers: they are saved and restored with the weights, and change only when
the trainer calls `update_normalizer`. Checkpoints are safetensors files with one JSON header
entry (`CheckpointMeta`): format, version, network sizes, policy version, K, L, row size,
creation time. Never pickle. Format version 2 added the normaliser buffers; files of any other
version are refused with a clear error.
"""

from __future__ import annotations

import itertools
import json
import math
import os
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import safetensors
import safetensors.torch
import torch
from torch import nn

from agentic_exec.config import Config
from agentic_exec.contract import (
    ACTION_DIM,
    DECISION_INTERVAL,
    HIDDEN_SIZES,
    HISTORY_LENGTH,
    N_MODES,
    PROPRIO_DIM,
    ROW_DIM,
)
from agentic_exec.method.normalization import RunningNormalizer

__all__ = ["ACTION_DIM", "PROPRIO_DIM", "ROW_DIM", "N_MODES"]  # re-exported for callers of the network

FORMAT_NAME = "agentic-exec/agentic-policy"
FORMAT_VERSION = 2
_METADATA_KEY = "agentic_exec"


class CheckpointError(ValueError):
    """A file is not a policy checkpoint this code reads, or does not fit this supervisor."""


class NetworkConfig(Config):
    """Sizes of the actor-critic. Defaults: 2 x 256 tanh for both, as CleanRL's PPO uses for
    vector observations (our 500-entry observation needs no wider); orthogonal init."""

    obs_dim: int = HISTORY_LENGTH * ROW_DIM
    """Actor input L x ROW_DIM (L = HISTORY_LENGTH nominal steps)."""
    privileged_dim: int = 0
    """Extra critic input (privileged simulator state); 0: the critic sees the observation only."""
    actor_hidden: tuple[int, ...] = HIDDEN_SIZES
    critic_hidden: tuple[int, ...] = HIDDEN_SIZES
    activation: str = "tanh"
    """"tanh" or "relu"; tanh keeps the hidden activations bounded."""
    obs_clip: float = 10.0
    """Normalised inputs (actor observation and privileged vector) are clipped to +-obs_clip, so a
    feature far outside what the trainer has seen (a constant feature that suddenly moves) cannot
    saturate the network; 10 standard deviations never clips ordinary data."""

    def check(self) -> list[str]:
        problems = []
        if self.obs_dim < 1 or self.privileged_dim < 0:
            problems.append(f"obs_dim={self.obs_dim} must be >= 1 and privileged_dim={self.privileged_dim} >= 0")
        if any(h < 1 for h in self.actor_hidden + self.critic_hidden):
            problems.append(f"hidden sizes {self.actor_hidden}, {self.critic_hidden} must be >= 1")
        if not self.obs_clip > 0:
            problems.append(f"obs_clip={self.obs_clip} must be > 0")
        if self.activation not in _ACTIVATIONS:
            problems.append(f"activation={self.activation!r} must be one of {sorted(_ACTIVATIONS)}")
        return problems


_ACTIVATIONS = {"tanh": nn.Tanh, "relu": nn.ReLU}


def _mlp(sizes: list[int], activation: str, out_gain: float, generator: torch.Generator | None) -> nn.Sequential:
    layers: list[nn.Module] = []
    for i, (n_in, n_out) in enumerate(itertools.pairwise(sizes)):
        linear = nn.Linear(n_in, n_out)
        last = i == len(sizes) - 2
        nn.init.orthogonal_(linear.weight, out_gain if last else math.sqrt(2.0), generator=generator)
        nn.init.zeros_(linear.bias)
        layers.append(linear)
        if not last:
            layers.append(_ACTIVATIONS[activation]())
    return nn.Sequential(*layers)


class ActorCritic(nn.Module):
    """Actor: obs [B, obs_dim] -> logits [B, 4] (categorical over ExecutionMode). Critic:
    [obs, privileged] [B, obs_dim + privileged_dim] -> value [B]. The actor never sees the
    privileged part. Output gains 0.01 (actor: near-uniform start) and 1.0 (critic), as CleanRL.

    Inputs are normalised inside (`obs_norm`, `priv_norm`): callers always pass raw observations.
    `update_normalizer` is the only way the statistics change."""

    def __init__(self, config: NetworkConfig, seed: int | None = None):
        super().__init__()
        self.config = config
        self.obs_norm = RunningNormalizer(config.obs_dim, config.obs_clip)
        self.priv_norm = RunningNormalizer(config.privileged_dim, config.obs_clip)
        # a private generator: seeding must not reset the process's global torch RNG
        gen = None if seed is None else torch.Generator().manual_seed(seed)
        self.actor = _mlp([config.obs_dim, *config.actor_hidden, N_MODES], config.activation, 0.01, gen)
        self.critic = _mlp(
            [config.obs_dim + config.privileged_dim, *config.critic_hidden, 1], config.activation, 1.0, gen
        )

    def logits(self, obs: torch.Tensor) -> torch.Tensor:
        """Raw observations [B, obs_dim] -> mode logits [B, 4]."""
        return self.actor(self.obs_norm(obs))

    def distribution(self, obs: torch.Tensor) -> torch.distributions.Categorical:
        return torch.distributions.Categorical(logits=self.logits(obs))

    def value(self, obs: torch.Tensor, privileged: torch.Tensor | None = None) -> torch.Tensor:
        """Raw observations [B, obs_dim] (+ raw privileged [B, P]) -> values [B]."""
        return self.critic(self._critic_input(self.obs_norm(obs), privileged)).squeeze(-1)

    def _critic_input(self, normalized_obs: torch.Tensor, privileged: torch.Tensor | None) -> torch.Tensor:
        if not self.config.privileged_dim:
            return normalized_obs
        if privileged is None:
            raise ValueError(f"the critic needs a privileged input of {self.config.privileged_dim}")
        return torch.cat([normalized_obs, self.priv_norm(privileged)], dim=-1)

    def evaluate(self, obs, modes, privileged=None):
        """PPO's (log_prob of `modes`, entropy, value), each [B], for a batch of raw inputs. The
        log-probabilities are the float32 log_softmax of the logits, the arithmetic of
        LearnedPolicy.act, so the trainer recomputes exactly what the sampling policy reported."""
        x = self.obs_norm(obs)  # once for actor and critic
        log_probs = torch.log_softmax(self.actor(x), dim=-1)
        log_prob = log_probs.gather(-1, modes.long().unsqueeze(-1)).squeeze(-1)
        entropy = -(log_probs.exp() * log_probs).sum(-1)
        return log_prob, entropy, self.critic(self._critic_input(x, privileged)).squeeze(-1)

    def update_normalizer(self, obs, privileged=None) -> None:
        """Merge a batch of raw inputs (obs [N, obs_dim], privileged [N, P] when P > 0; tensors or
        arrays) into the normalisers' running statistics. The trainer calls this once per batch
        (before `ppo_update`: docs/training.md, Input normaliser); inference never does, so a
        deployed policy's behaviour is fixed by its checkpoint."""
        if self.config.privileged_dim and privileged is None:
            raise ValueError(f"update_normalizer needs the privileged batch ({self.config.privileged_dim} features)")
        self.obs_norm.update(obs)
        if self.config.privileged_dim:
            self.priv_norm.update(privileged)


@dataclass(frozen=True)
class CheckpointMeta:
    """The JSON header of a checkpoint (safetensors `__metadata__["agentic_exec"]`)."""

    network: NetworkConfig = field(default_factory=NetworkConfig)
    policy_version: int = 0
    generation: int = 0
    """Generation of the trainer that published it (bumped on every trainer restart)."""
    decision_interval: int = DECISION_INTERVAL
    history_length: int = HISTORY_LENGTH
    row_dim: int = ROW_DIM
    created: float = field(default_factory=time.time)
    """Unix time the checkpoint was made."""
    notes: dict = field(default_factory=dict)
    """Free-form JSON-able extras (trainer step, task, seed)."""

    def to_dict(self) -> dict:
        out = asdict(self)
        out["network"] = self.network.to_dict()
        return {"format": FORMAT_NAME, "format_version": FORMAT_VERSION, **out}

    @classmethod
    def from_dict(cls, data: dict) -> CheckpointMeta:
        data = dict(data)
        data.pop("format", None), data.pop("format_version", None)
        data["network"] = NetworkConfig(**data["network"])
        return cls(**data)


def save_checkpoint(network: ActorCritic, meta: CheckpointMeta, path: str | Path) -> Path:
    """Write weights + metadata as safetensors; atomic (temp file + rename), so a supervisor
    loading `path` while a trainer publishes never reads half a file."""
    if network.config != meta.network:
        raise ValueError(f"network config {network.config} differs from the metadata's {meta.network}")
    if meta.network.obs_dim != meta.history_length * meta.row_dim:
        raise ValueError(f"obs_dim {meta.network.obs_dim} != history_length {meta.history_length} x {meta.row_dim}")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tensors = {k: v.detach().cpu().contiguous() for k, v in network.state_dict().items()}
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    safetensors.torch.save_file(tensors, str(tmp), metadata={_METADATA_KEY: json.dumps(meta.to_dict())})
    os.replace(tmp, path)
    return path


def load_checkpoint(
    path: str | Path,
    *,
    obs_dim: int | None = None,
    decision_interval: int | None = None,
    history_length: int | None = None,
) -> tuple[ActorCritic, CheckpointMeta]:
    """Read a checkpoint written by `save_checkpoint`. Raises FileNotFoundError, or CheckpointError
    for a file that is not one (or of another format version), weights that do not fit the header,
    or a header that differs from the given expectations."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"no policy checkpoint at {path}")
    try:
        with safetensors.safe_open(str(path), framework="pt") as f:
            header = (f.metadata() or {}).get(_METADATA_KEY)
            tensors = {k: f.get_tensor(k) for k in f.keys()}  # noqa: SIM118 (safe_open is not a dict)
    except Exception as exc:  # safetensors raises its own error types for foreign files
        raise CheckpointError(f"{path}: not a safetensors file: {exc}") from exc
    if header is None:
        raise CheckpointError(f"{path}: safetensors file without an {_METADATA_KEY!r} header; not a policy checkpoint")
    try:
        raw = json.loads(header)
    except json.JSONDecodeError as exc:
        raise CheckpointError(f"{path}: header is not JSON: {exc}") from exc
    if raw.get("format") != FORMAT_NAME or raw.get("format_version") != FORMAT_VERSION:
        raise CheckpointError(
            f"{path}: format {raw.get('format')!r} version {raw.get('format_version')!r}; "
            f"this code reads {FORMAT_NAME!r} version {FORMAT_VERSION}"
        )
    try:
        meta = CheckpointMeta.from_dict(raw)
    except (TypeError, ValueError, KeyError) as exc:
        raise CheckpointError(f"{path}: bad header: {exc}") from exc
    wanted = {
        "obs_dim": (obs_dim, meta.network.obs_dim),
        "decision_interval": (decision_interval, meta.decision_interval),
        "history_length": (history_length, meta.history_length),
    }
    wrong = [
        f"{k} is {have}, this supervisor needs {want}" for k, (want, have) in wanted.items() if want not in (None, have)
    ]
    if wrong:
        raise CheckpointError(f"{path}: checkpoint does not fit: " + "; ".join(wrong))
    network = ActorCritic(meta.network)
    try:
        network.load_state_dict(tensors, strict=True)
    except RuntimeError as exc:  # missing/unexpected keys, wrong shapes
        raise CheckpointError(f"{path}: weights do not match the header's network {meta.network}: {exc}") from exc
    return network.eval(), meta

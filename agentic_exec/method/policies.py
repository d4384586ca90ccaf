"""Agentic policies (paper §IV-C, docs/method.md#agentic-policy): what picks EXECUTE / RETRY / REPAIR / RESET from
the actor observation, behind one interface, plus the thread-safe holder that hot-swaps them.

- `AlwaysExecutePolicy`: never intervenes (the paper's "w/o agentic" baseline).
- `ThresholdPolicy`: a hand-tuned rule on q_agg read from the observation's newest row.
- `OraclePolicy` (`oracle.py`): decides on privileged simulator facts; a diagnostic that bounds
  what any agentic policy can add, never a deployment.
- `LearnedPolicy`: the PPO actor-critic `ActorCritic` (torch MLPs), loaded from a safetensors
  checkpoint with a JSON header (`save_checkpoint` / `load_checkpoint`).

Observation layout (shared with `session.py`): L rows of D = 25 float32, oldest first, flattened;
row = [proprio (16), action (7), q_local, q_global] of one nominal step. Before L nominal steps
exist, the missing oldest rows are zeros.

Policies are immutable after construction and may be called from many threads at once. Per-session
memory (only ThresholdPolicy has any) lives in the object `new_state()` returns, which the caller
keeps per session and passes back to `act`.
"""

from __future__ import annotations

import logging
import threading
import time
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from agentic_exec.config import Config
from agentic_exec.contract import (
    ALWAYS_EXECUTE,
    N_MODES,
    ROW_ACTION,
    ROW_DIM,
    ROW_Q_GLOBAL,
    ROW_Q_LOCAL,
    THRESHOLD,
    ExecutionMode,
)
from agentic_exec.method.network import (
    ActorCritic,
    CheckpointMeta,
    NetworkConfig,
    load_checkpoint,
    save_checkpoint,
)

log = logging.getLogger(__name__)


class AgenticPolicy:
    """The contract every agentic policy keeps.

    `act(obs, explore, rng, state=None, privileged=None, oracle=None) -> (mode, log_prob, value)`:
    obs is the flattened actor observation float32 [L * ROW_DIM]; `explore` samples the mode
    (training), otherwise the most likely one is taken; `rng` is the session's np.random.Generator;
    `state` what `new_state()` returned for this session; `privileged` the critic's extra input
    (training only); `oracle` the step's `OracleFacts`, sent only to a policy that
    `reads_oracle_facts` (the oracle). log_prob is that of the returned mode under the policy's distribution (0.0 for a
    deterministic rule); value the critic's estimate (0.0 without a critic).
    """

    #: One of `contract.POLICY_NAMES`, or "learned" (SupervisorConfig.policy).
    kind: str = "abstract"
    #: Version published with every decision; 0 for the fixed rules.
    version: int = 0
    #: Generation of the trainer that published it; 0 for a policy no trainer published.
    generation: int = 0
    #: Whether `act` needs the simulator's OracleFacts (only the oracle, a diagnostic).
    reads_oracle_facts: bool = False

    def new_state(self) -> Any:
        """Per-session memory; None for a memoryless policy."""
        return None

    def act(
        self, obs: np.ndarray, explore: bool, rng: np.random.Generator, state: Any = None, privileged=None, oracle=None
    ) -> tuple[ExecutionMode, float, float]:
        raise NotImplementedError

    def describe(self) -> dict:
        """JSON-able description for people and tools."""
        return {"kind": self.kind, "version": self.version}


class AlwaysExecutePolicy(AgenticPolicy):
    """EXECUTE at every decision: the frozen policy runs unregulated."""

    kind = ALWAYS_EXECUTE

    def act(self, obs, explore, rng, state=None, privileged=None, oracle=None):
        return ExecutionMode.EXECUTE, 0.0, 0.0


# --- the hand-tuned rule ------------------------------------------------------------------------


class ThresholdConfig(Config):
    """Constants of `ThresholdPolicy`. Reference points (docs/quality.md): nominal execution sits
    near q_local 0.88 / q_global 0.8 (q_agg ~ 0.84; ~0.94 without a library, where q_global = 1);
    a stalled arm's q_local falls toward 0.27 within ~2-3 decision intervals."""

    lam: float = 0.5
    """lambda of q_agg; the supervisor sets it to QualityConfig.lam so the rule ranks as rollback does."""
    retry_below: float = 0.65
    """t1: q_agg under this is degraded. Between nominal (~0.84) and a stall whose pose still
    matches the references (0.5 x 0.27 + 0.5 x 0.8 ~ 0.54). Without a library q_agg >= 0.5 and
    this needs q_local < 0.3 (a long stall); raise it to ~0.7 when running without libraries."""
    repair_below: float = 0.45
    """t2: q_agg under this is severe, both scores low (needs a library): roll back further, out of contact."""
    min_command: float = 0.1
    """Degradation only counts while the frozen policy commands motion: mean |a[:3]| over the last
    K rows >= this (0.1 = 5 mm/step). A policy closing the gripper commands no translation and its
    q_local falls as for a stall; that is not a reason to roll back. 0 disables the check."""
    command_rows: int = 5
    """Rows (nominal steps) averaged for min_command: one decision interval."""
    cooldown: int = 1
    """Decisions after a RETRY/REPAIR that always EXECUTE: the W = 10-step window (2 decisions)
    must refill with post-rollback steps before quality says anything about the rollback."""
    memory: int = 4
    """A RETRY within this many past decisions that did not help escalates the next one to REPAIR."""
    min_gain: float = 0.05
    """q_agg gain over the value at that RETRY that counts as "it helped"."""
    reset_after: int = 3
    """RESET once this many recoveries in a row left q_agg under t1 (the episode is a failure)."""

    def check(self) -> list[str]:
        problems = []
        if not 0.0 <= self.lam <= 1.0:
            problems.append(f"lam={self.lam} must be in [0, 1]")
        if not 0.0 <= self.repair_below <= self.retry_below <= 1.0:
            problems.append(f"need 0 <= repair_below ({self.repair_below}) <= retry_below ({self.retry_below}) <= 1")
        if self.min_command < 0 or self.command_rows < 1:
            problems.append(f"min_command={self.min_command} must be >= 0 and command_rows={self.command_rows} >= 1")
        if self.cooldown < 0 or self.memory < 1 or self.reset_after < 1:
            problems.append(
                f"cooldown={self.cooldown} must be >= 0, memory={self.memory} and reset_after={self.reset_after} >= 1"
            )
        return problems


@dataclass
class ThresholdState:
    """One session's memory for the rule: recent (mode, q_agg) and the recovery streak."""

    recent: deque = field(default_factory=lambda: deque(maxlen=16))
    since_recovery: int = 1 << 30
    failed_recoveries: int = 0


class ThresholdPolicy(AgenticPolicy):
    """At each decision, with q = q_agg of the newest row:

    1. q >= t1: EXECUTE (and the recovery streak is over).
    2. within `cooldown` decisions of the last rollback, or the frozen policy commands (almost)
       no translation: EXECUTE (let the window refill; low q_local is then no evidence).
    3. `reset_after` recoveries in a row have not brought q back over t1: RESET.
    4. q < t2, or a RETRY in the last `memory` decisions left q within `min_gain` of its value
       then: REPAIR.
    5. otherwise RETRY.

    Deterministic: `explore` is ignored and log_prob is 0 (probability 1). Needs the state from
    `new_state()`; without one it behaves as if each decision were the session's first.
    """

    kind = THRESHOLD

    def __init__(self, config: ThresholdConfig | None = None):
        self.config = config or ThresholdConfig()

    def new_state(self) -> ThresholdState:
        return ThresholdState(recent=deque(maxlen=self.config.memory))

    def act(self, obs, explore, rng, state=None, privileged=None, oracle=None):
        cfg = self.config
        state = state if state is not None else self.new_state()
        rows = np.asarray(obs, dtype=np.float32).reshape(-1, ROW_DIM)
        q = cfg.lam * float(rows[-1, ROW_Q_LOCAL]) + (1.0 - cfg.lam) * float(rows[-1, ROW_Q_GLOBAL])
        recent = rows[-cfg.command_rows :, ROW_ACTION][:, :3]
        commanding = float(np.linalg.norm(recent, axis=1).mean()) >= cfg.min_command
        mode = self._choose(q, commanding, state)
        state.recent.append((mode, q))
        if mode in (ExecutionMode.RETRY, ExecutionMode.REPAIR):
            state.since_recovery, state.failed_recoveries = 0, state.failed_recoveries + 1
        else:
            state.since_recovery += 1
        return mode, 0.0, 0.0

    def _choose(self, q: float, commanding: bool, state: ThresholdState) -> ExecutionMode:
        cfg = self.config
        if q >= cfg.retry_below:
            state.failed_recoveries = 0
            return ExecutionMode.EXECUTE
        if state.since_recovery < cfg.cooldown or not commanding:
            return ExecutionMode.EXECUTE
        if state.failed_recoveries >= cfg.reset_after:
            return ExecutionMode.RESET
        retry_failed = any(m == ExecutionMode.RETRY and q < q_then + cfg.min_gain for m, q_then in state.recent)
        if q < cfg.repair_below or retry_failed:
            return ExecutionMode.REPAIR
        return ExecutionMode.RETRY

    def describe(self) -> dict:
        return {**super().describe(), "config": self.config.to_dict()}


# --- the learned policy -------------------------------------------------------------------------


class LearnedPolicy(AgenticPolicy):
    """An `ActorCritic` for inference (eval mode, no autograd).

    The critic runs when it can: always when privileged_dim is 0, else only when a privileged
    vector is given; otherwise value is 0.0 (deployment has no privileged state)."""

    kind = "learned"

    def __init__(self, network: ActorCritic, meta: CheckpointMeta, source: str | None = None):
        self.network = network.eval()
        self.meta = meta
        self.version = meta.policy_version
        self.generation = meta.generation
        self.source = source

    @classmethod
    def random(cls, config: NetworkConfig | None = None, *, seed: int = 0, **meta_fields) -> LearnedPolicy:
        """Freshly initialised weights (tests; the trainer's version 0). `meta_fields` go to CheckpointMeta."""
        config = config or NetworkConfig()
        return cls(ActorCritic(config, seed=seed), CheckpointMeta(network=config, **meta_fields))

    @classmethod
    def load_checkpoint(cls, path: str | Path, **expect) -> LearnedPolicy:
        """`load_checkpoint(path, **expect)` wrapped as a policy."""
        network, meta = load_checkpoint(path, **expect)
        return cls(network, meta, source=str(path))

    def save_checkpoint(self, path: str | Path) -> Path:
        return save_checkpoint(self.network, self.meta, path)

    def act(self, obs, explore, rng, state=None, privileged=None, oracle=None):
        cfg = self.meta.network
        obs = np.asarray(obs, dtype=np.float32).reshape(-1)
        if obs.shape[0] != cfg.obs_dim:
            raise ValueError(f"observation has {obs.shape[0]} entries, the policy expects {cfg.obs_dim}")
        priv = None
        if cfg.privileged_dim and privileged is not None:
            priv = np.asarray(privileged, dtype=np.float32).reshape(-1)
            if priv.shape[0] != cfg.privileged_dim:
                raise ValueError(
                    f"privileged vector has {priv.shape[0]} entries, the critic expects {cfg.privileged_dim}"
                )
        with torch.inference_mode():
            x = torch.from_numpy(obs.copy()).unsqueeze(0)
            # float32 log_softmax, as torch's Categorical computes it, so the trainer's recomputed
            # log-probabilities match these (PPO's first ratio is 1)
            log_probs = torch.log_softmax(self.network.logits(x)[0], dim=-1).numpy().astype(np.float64)
            value = 0.0
            if cfg.privileged_dim == 0 or priv is not None:
                p = None if priv is None else torch.from_numpy(priv.copy()).unsqueeze(0)
                value = float(self.network.value(x, p)[0])
        if explore:
            cdf = np.cumsum(np.exp(log_probs))
            # inverse CDF with one uniform from the session's generator (reproducible per seed)
            mode = int(min(np.searchsorted(cdf, rng.random() * cdf[-1], side="right"), N_MODES - 1))
        else:
            mode = int(np.argmax(log_probs))
        return ExecutionMode(mode), float(log_probs[mode]), value

    def describe(self) -> dict:
        return {**super().describe(), "source": self.source, **self.meta.to_dict()}


# --- holder ---------------------------------------------------------------------------


def _rank(policy: AgenticPolicy) -> tuple[int, int]:
    return (policy.generation, policy.version)


class PolicyHolder:
    """The supervisor's current policy and its version; thread-safe.

    Sessions call `current()` at each decision, so a swap takes effect at the next decision of
    every live session without interrupting any. `expect` (obs_dim, decision_interval,
    history_length) is what every checkpoint loaded here must match."""

    def __init__(self, policy: AgenticPolicy, **expect):
        self._lock = threading.Lock()
        self._expect = expect
        self._policy = policy
        self._loaded_at = time.time()
        self._swaps = 0

    def current(self) -> tuple[AgenticPolicy, int]:
        """(policy, version), read together."""
        with self._lock:
            return self._policy, self._policy.version

    @property
    def name(self) -> str:
        return self.current()[0].kind

    @property
    def version(self) -> int:
        return self.current()[1]

    def set_policy(self, policy: AgenticPolicy) -> int:
        """Swap in `policy`; returns its version."""
        with self._lock:
            previous = self._policy
            self._policy, self._loaded_at, self._swaps = policy, time.time(), self._swaps + 1
        if policy.kind == previous.kind == "learned" and policy.version < previous.version:
            log.warning("policy version went back from %d to %d", previous.version, policy.version)
        log.info("agentic policy now %s version %d", policy.kind, policy.version)
        return policy.version

    def set_if_newer(self, policy: AgenticPolicy) -> bool:
        """Swap in a learned `policy` only when its (generation, version) is newer than the current
        learned policy's (any learned policy replaces a fixed rule); returns whether it swapped.
        Idempotent: offering the same version twice swaps once, an older one never."""
        with self._lock:
            current = self._policy
            if current.kind == "learned" and _rank(policy) <= _rank(current):
                return False
        self.set_policy(policy)
        return True

    def load_checkpoint(self, path: str | Path) -> int:
        """Load a learned checkpoint and swap it in; returns its version. On any error (raised:
        CheckpointError, OSError) the current policy stays."""
        return self.set_policy(LearnedPolicy.load_checkpoint(path, **self._expect))

    def describe(self) -> dict:
        with self._lock:
            policy, loaded_at, swaps = self._policy, self._loaded_at, self._swaps
        info = policy.describe()
        info.update(name=policy.kind, loaded_at=loaded_at, swaps=swaps)
        return info

"""One supervised episode, as plain Python (no gRPC): step records in, a decision every K-th
nominal step out (paper §IV-C, docs/method.md#agentic-policy and #recovery).

Each nominal step (`StepRecord.recovery` false) is fed, in this order, to
- the QualityMonitor: pose *after* the step (proprio) with the action that reached it;
- the NominalHistory (pose, q_agg, contact) that rollback targets are chosen from;
- the actor history: the row [proprio (16), action (7), q_local, q_global] of this step.
Recovery steps are checked for order and shape, counted in `steps`, and go into none of them.

After the n-th nominal step with n % K == 0 the session asks the agentic policy for a mode and
returns a `Decision`; on every other step it returns None. The actor observation is the last L
rows, oldest first, flattened to [L * 25] float32. Before L nominal steps exist the missing
*oldest* rows are zeros (the newest row is always the current step, where the rules read q):
at the first decision (n = K = 5) rows 0..14 are zero and rows 15..19 hold steps 1..5.
"""

from __future__ import annotations

import logging
import threading
import time
from collections import deque
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from pydantic import Field

from agentic_exec.config import Config
from agentic_exec.contract import (
    ACTION_DIM,
    DECISION_INTERVAL,
    HISTORY_LENGTH,
    PROPRIO_DIM,
    ROW_ACTION,
    ROW_DIM,
    ROW_PROPRIO,
    ROW_Q_GLOBAL,
    ROW_Q_LOCAL,
    STATE,
    ExecutionMode,
    OracleFacts,
)
from agentic_exec.method.policies import PolicyHolder
from agentic_exec.method.quality import QualityConfig, QualityMonitor
from agentic_exec.method.recovery import NominalHistory, RecoveryConfig, RecoveryTarget, select_target
from agentic_exec.method.references import LibraryFormatError, LibraryMismatchError, ReferenceLibrary

log = logging.getLogger(__name__)


class SessionError(ValueError):
    """A message that breaks the episode protocol (order, shape, state); the episode cannot go on."""


class SessionConfig(Config):
    """Constants of a supervision session."""

    decision_interval: int = DECISION_INTERVAL
    """K: a decision after every K-th nominal step."""
    history_length: int = HISTORY_LENGTH
    """L: nominal steps in the actor observation."""
    quality: QualityConfig = Field(default_factory=QualityConfig)
    """Quality metrics; c / alpha None: the reference library's calibrated values."""
    c_without_library: float = 0.5
    """c used when a task has no reference library (nothing to calibrate from): a step achieving
    half its commanded translation scores E_norm = 0.5. An uncalibrated stand-in; build libraries."""
    recovery: RecoveryConfig = Field(default_factory=RecoveryConfig)
    references_dir: Path | None = None
    """Directory of reference libraries (`references.library_filename`); None: no q_global."""
    max_series: int = 4096
    """Per-step quality samples kept per session for inspection (an episode has <= ~1000)."""

    def check(self) -> list[str]:
        if self.decision_interval < 1 or self.history_length < 1:
            return [f"decision_interval={self.decision_interval} and history_length must be >= 1"]
        if not self.c_without_library > 0 or self.max_series < 1:
            return [f"c_without_library={self.c_without_library} must be > 0 and max_series >= 1"]
        return []

    @property
    def obs_dim(self) -> int:
        return self.history_length * ROW_DIM


@dataclass(frozen=True)
class EpisodeInfo:
    """What EpisodeStart says about the episode."""

    episode_id: str
    task_id: str
    low_level_policy: str = ""
    explore: bool = False
    seed: int = 0
    worker_id: str = ""
    sequence: int = 0


@dataclass(frozen=True)
class StepRecord:
    """One control step, decoded: proprio float32 [16] after the step, action float32 [7]."""

    step: int
    proprio: np.ndarray
    action: np.ndarray
    contact: bool = False
    recovery: bool = False
    privileged: np.ndarray | None = None
    #: The disturbance replaced the frozen policy's action at this step (StepRecord.pushed).
    pushed: bool = False
    #: The simulator's facts, for the oracle supervisor only (a diagnostic).
    oracle: OracleFacts | None = None


@dataclass(frozen=True)
class Decision:
    """A decision at nominal step `nominal_step` (a multiple of K), triggered by control step `step`."""

    nominal_step: int
    step: int
    mode: ExecutionMode
    target: RecoveryTarget | None
    q_local: float
    q_global: float
    policy_version: int
    generation: int
    actor_obs: np.ndarray
    log_prob: float
    value: float
    time: float
    """Unix time of the decision."""
    latency_ms: float
    """From the record's arrival (or the `step` call) to the decision."""
    privileged: np.ndarray | None = None
    """The critic's privileged input at the decision (training episodes only)."""


class ReferenceCache:
    """Reference libraries by (low-level policy, task id), loaded once and shared by sessions.

    A task without a usable library gets None (q_global stays 1) and one warning per task."""

    def __init__(self, directory: Path | None, quality: QualityConfig):
        self.directory, self.quality = directory, quality
        self._lock = threading.Lock()
        self._cache: dict[tuple[str, str], ReferenceLibrary | None] = {}

    def get(self, low_level_policy: str, task_id: str) -> ReferenceLibrary | None:
        key = (low_level_policy, task_id)
        with self._lock:  # held while loading: two sessions of one new task load it once
            if key not in self._cache:
                self._cache[key] = self._load(low_level_policy, task_id)
            return self._cache[key]

    def _load(self, low_level_policy: str, task_id: str) -> ReferenceLibrary | None:
        if self.directory is None:
            return None
        suite, _, index = task_id.rpartition("/")
        if not suite or not index.isdigit():
            log.warning("task_id %r is not '<suite>/<index>'; no reference library, q_global stays 1", task_id)
            return None
        try:
            library = ReferenceLibrary.find(self.directory, low_level_policy, suite, int(index))
            QualityMonitor(self.quality, library)  # refuses a library built with other feature settings
        except FileNotFoundError as exc:
            log.warning("%s; q_global stays 1 for %s / %s", exc, low_level_policy, task_id)
            return None
        except (LibraryFormatError, LibraryMismatchError, ValueError) as exc:
            log.error("reference library unusable for %s / %s (%s); q_global stays 1", low_level_policy, task_id, exc)
            return None
        log.info("reference library for %s / %s: %d trajectories", low_level_policy, task_id, len(library.lengths))
        return library


class SupervisionSession:
    """The supervisor's side of one episode. `step` and `end` are called from one thread (the
    episode's stream); `snapshot` data may be read from any thread under `lock`.

    Raises SessionError for: a step whose index is not previous + 1 (the first must be 0), a
    proprio or action of the wrong shape or with non-finite values, a step or end after end.
    """

    def __init__(
        self,
        info: EpisodeInfo,
        config: SessionConfig,
        holder: PolicyHolder,
        library: ReferenceLibrary | None = None,
    ):
        if not info.episode_id:
            raise SessionError("start: episode_id is empty")
        if not info.task_id:
            raise SessionError(f"start of {info.episode_id!r}: task_id is empty")
        self.info, self.config, self.holder, self.library = info, config, holder, library
        quality = config.quality
        if library is None and quality.c is None:
            quality = _replace_c(quality, config.c_without_library)
        self.monitor = QualityMonitor(quality, library)
        self.history = NominalHistory(config.recovery.repair_horizon)
        self._rows = np.zeros((config.history_length, ROW_DIM), dtype=np.float32)
        self._head = 0  # next row to write; rows[head:] then rows[:head] is oldest-first
        self.rng = np.random.default_rng(info.seed)
        self._policy_state: tuple[object, object] | None = None  # (policy it belongs to, its state)
        self.lock = threading.Lock()
        self.started_at = time.time()
        self.ended_at: float | None = None
        self.steps = 0
        self.nominal_steps = 0
        self.last_step = -1
        self.status = "live"
        self.success: bool | None = None
        self.reason = ""
        self.series: deque[tuple[int, float, float]] = deque(maxlen=config.max_series)
        self.decisions: deque[Decision] = deque(maxlen=config.max_series)
        self.mode_counts = dict.fromkeys(ExecutionMode, 0)
        #: Every decision of a training (explore) episode, in order, for the trainer (not bounded
        #: by max_series: an episode has at most a few hundred).
        self.training_decisions: list[Decision] = []
        #: The newest privileged vector a step record carried (the final state, for bootstrapping).
        self.last_privileged: np.ndarray | None = None
        self.recovery_steps = 0

    @property
    def episode_id(self) -> str:
        return self.info.episode_id

    @property
    def q_local(self) -> float:
        return self.monitor.q_local

    @property
    def q_global(self) -> float:
        return self.monitor.q_global

    def step(self, record: StepRecord, received_at: float | None = None) -> Decision | None:
        """Take one step record; returns the Decision at every K-th nominal step, else None.
        `received_at` (time.perf_counter()) is when the record arrived, for the latency figure."""
        t0 = time.perf_counter() if received_at is None else received_at
        if self.status != "live":
            raise SessionError(f"episode {self.episode_id!r}: step {record.step} after the episode {self.status}")
        if record.step != self.last_step + 1:
            expected = self.last_step + 1
            raise SessionError(f"episode {self.episode_id!r}: step {record.step} out of order, expected {expected}")
        proprio = _vector(record.proprio, PROPRIO_DIM, "proprio", record.step)
        action = _vector(record.action, ACTION_DIM, "action", record.step)
        with self.lock:
            self.last_step, self.steps = record.step, self.steps + 1
            if record.privileged is not None:
                self.last_privileged = record.privileged
            if record.recovery:
                self.recovery_steps += 1
                return None  # recovery steps are not execution history (docs/method.md#recovery)
            pos, quat = proprio[STATE["eef_pos"]], proprio[STATE["eef_quat_xyzw"]]
            sample = self.monitor.update(pos, quat, proprio[STATE["gripper_qpos"]], action)
            joints = proprio[STATE["joint_pos"]]
            self.history.append(
                record.step, pos, quat, sample.q_agg, record.contact, float(action[6]), record.pushed, joints
            )
            row = self._rows[self._head]
            row[ROW_PROPRIO], row[ROW_ACTION] = proprio, action
            row[ROW_Q_LOCAL], row[ROW_Q_GLOBAL] = sample.q_local, sample.q_global
            self._head = (self._head + 1) % self.config.history_length
            self.nominal_steps += 1
            self.series.append((record.step, sample.q_local, sample.q_global))
        if self.nominal_steps % self.config.decision_interval:
            return None
        return self._decide(record, t0)

    def observation(self) -> np.ndarray:
        """The actor observation now: float32 [L * 25], oldest row first, zero rows before the first."""
        return np.concatenate((self._rows[self._head :], self._rows[: self._head])).reshape(-1)

    def _decide(self, record: StepRecord, t0: float) -> Decision:
        policy, version = self.holder.current()
        if self._policy_state is None or self._policy_state[0] is not policy:
            # first decision, or the holder swapped policies: the new one starts with fresh memory
            self._policy_state = (policy, policy.new_state())
        obs = self.observation()
        try:
            if policy.reads_oracle_facts and record.oracle is None:
                raise ValueError(f"policy {policy.kind!r} reads oracle facts and the worker sent none")
            mode, log_prob, value = policy.act(
                obs, self.info.explore, self.rng, self._policy_state[1], record.privileged, oracle=record.oracle
            )
        except ValueError as exc:  # e.g. a privileged vector the critic does not take
            raise SessionError(f"episode {self.episode_id!r} step {record.step}: {exc}") from exc
        mode = ExecutionMode(mode)
        target = None
        if mode in (ExecutionMode.RETRY, ExecutionMode.REPAIR):
            target = select_target(self.history, mode, self.config.recovery)
            if target is None:  # REPAIR without a contact-free step under repair_fallback="none"
                retry = select_target(self.history, ExecutionMode.RETRY, self.config.recovery)
                target = RecoveryTarget(mode, retry.entry, fallback=True, gripper=retry.gripper, joints=retry.joints)
        decision = Decision(
            nominal_step=self.nominal_steps,
            step=record.step,
            mode=mode,
            target=target,
            q_local=self.monitor.q_local,
            q_global=self.monitor.q_global,
            policy_version=version,
            generation=policy.generation,
            actor_obs=obs,
            log_prob=float(log_prob),
            value=float(value),
            time=time.time(),
            latency_ms=(time.perf_counter() - t0) * 1000.0,
            privileged=record.privileged,
        )
        with self.lock:
            self.decisions.append(decision)
            if self.info.explore:
                self.training_decisions.append(decision)
            self.mode_counts[mode] += 1
        return decision

    def end(self, status: str, success: bool | None = None, reason: str = "") -> bool:
        """Close the session: "finished" (EpisodeEnd), "cancelled" or "error". Idempotent:
        returns False (and changes nothing) when it was already closed."""
        with self.lock:
            if self.status != "live":
                return False
            self.status, self.success, self.reason, self.ended_at = status, success, reason, time.time()
            return True


def _replace_c(quality: QualityConfig, c: float) -> QualityConfig:
    data = quality.to_dict()
    data["c"] = c
    return QualityConfig.from_dict(data)


def _vector(value: np.ndarray, size: int, name: str, step: int) -> np.ndarray:
    array = np.asarray(value)
    if array.shape != (size,):
        raise SessionError(f"step {step}: {name} has shape {list(array.shape)}, expected [{size}]")
    array = array.astype(np.float32, copy=False)
    if not np.isfinite(array).all():
        raise SessionError(f"step {step}: {name} has non-finite values")
    return array

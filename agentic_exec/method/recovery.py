"""Rollback target selection on the nominal history (docs/method.md, Recovery).

- RETRY: the pose with the highest q_agg among the last M nominal steps.
- REPAIR: the pose with the highest q_agg among the contact-free steps of the last N (> M).
  When none of them is contact-free, `RecoveryConfig.repair_fallback` decides: "oldest" (default)
  takes the oldest step of the N, the one nearest to before contact began; "none" returns None
  so the caller chooses. The returned target says which happened (`fallback`).
- RESET and EXECUTE have no target.
- With `RecoveryConfig.skip_pushed`, a horizon that holds pushed steps (StepRecord.pushed: the
  disturbance replaced the frozen policy's action) offers only the steps before the first of them:
  the steps the push drove and those the policy took from where it was left are all near the
  displaced pose, and their q_agg need not be low. When the horizon starts inside or after the
  push, its unpushed steps are the candidates (all of them when every step is pushed).
- The gripper during the rollback: open (`RecoveryConfig.gripper = "open"`, the paper's), or
  "as-before": commanded as the policy commanded it at the target step, so an object held there
  is still held when the policy takes over again.
- The arm's posture: the servo drives the end-effector pose (`RecoveryConfig.posture = "pose"`,
  the paper's), or with "joints" also the joint posture the arm had at the target step (a 7-joint
  arm reaches one pose in many postures; the worker makes that posture the controller's
  null-space target during the rollback).
Ties in q_agg go to the most recent step (the shortest rollback).

The servo that drives the arm to a target runs on the simulation worker (`sim_worker.rollback`).
Rollback steps are not nominal: the caller must not feed them to the history or the quality monitor.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass

import numpy as np

from agentic_exec.config import Config
from agentic_exec.contract import ExecutionMode, Pose


@dataclass(frozen=True)
class HistoryEntry:
    """One nominal step as recovery sees it: the pose it reached, its q_agg, its contact flag and
    the gripper command executed at it (-1 open, +1 closed), whether a push drove it, and the
    arm's joint positions (float [7], None when not recorded)."""

    step: int
    pose: Pose
    q_agg: float
    contact: bool
    gripper: float = -1.0
    pushed: bool = False
    joints: np.ndarray | None = None


class RecoveryConfig(Config):
    """Rollback horizons (the paper fixes M=15, N=30) and the REPAIR fallback."""

    retry_horizon: int = 15
    """M: RETRY looks at this many most recent nominal steps."""
    repair_horizon: int = 30
    """N: REPAIR looks at this many; also the history's capacity."""
    repair_fallback: str = "oldest"
    """When no step of the N is contact-free: "oldest" (the oldest step) or "none" (no target)."""
    gripper: str = "open"
    """The gripper during a rollback: "open" (the paper's) or "as-before" (as commanded at the target step)."""
    skip_pushed: bool = False
    """Targets come from before the push when the horizon holds pushed steps (off: the paper's rule)."""
    posture: str = "pose"
    """What the rollback returns: "pose" (the end-effector's, the paper's) or "joints" (also the joint posture)."""

    def check(self) -> list[str]:
        problems = []
        if not 1 <= self.retry_horizon <= self.repair_horizon:
            problems.append(f"need 1 <= retry_horizon ({self.retry_horizon}) <= repair_horizon ({self.repair_horizon})")
        if self.repair_fallback not in ("oldest", "none"):
            problems.append(f"repair_fallback={self.repair_fallback!r} must be 'oldest' or 'none'")
        if self.gripper not in ("open", "as-before"):
            problems.append(f"gripper={self.gripper!r} must be 'open' or 'as-before'")
        if self.posture not in ("pose", "joints"):
            problems.append(f"posture={self.posture!r} must be 'pose' or 'joints'")
        return problems


@dataclass(frozen=True)
class RecoveryTarget:
    """Where a rollback should go, and why this entry (`fallback`: no contact-free step existed)."""

    mode: ExecutionMode
    entry: HistoryEntry
    fallback: bool = False
    #: The gripper command to hold during the rollback; None: the worker's default (open).
    gripper: float | None = None
    #: The joint posture to return to, float [7]; None: the end-effector pose only.
    joints: np.ndarray | None = None

    @property
    def pose(self) -> Pose:
        return self.entry.pose


class NominalHistory:
    """Ring buffer of the last `capacity` nominal steps (oldest first). Recovery steps stay out."""

    def __init__(self, capacity: int = RecoveryConfig.model_fields["repair_horizon"].default):
        if capacity < 1:
            raise ValueError(f"capacity={capacity} must be >= 1")
        self._entries: deque[HistoryEntry] = deque(maxlen=capacity)

    def append(
        self,
        step: int,
        eef_pos,
        eef_quat,
        q_agg: float,
        contact: bool,
        gripper: float = -1.0,
        pushed: bool = False,
        joints=None,
    ) -> None:
        pose = Pose.of(eef_pos, eef_quat)
        posture = None if joints is None else np.array(joints, dtype=np.float64)
        entry = HistoryEntry(int(step), pose, float(q_agg), bool(contact), float(gripper), bool(pushed), posture)
        self._entries.append(entry)

    def clear(self) -> None:
        self._entries.clear()

    def last(self, n: int) -> list[HistoryEntry]:
        """The most recent n entries (fewer if fewer exist), oldest first."""
        entries = list(self._entries)
        return entries[max(len(entries) - n, 0) :]

    def __len__(self) -> int:
        return len(self._entries)


def _best(entries: list[HistoryEntry]) -> HistoryEntry:
    # max over reversed order: the most recent of equal scores wins
    return max(reversed(entries), key=lambda e: e.q_agg)


def _before_push(entries: list[HistoryEntry]) -> list[HistoryEntry]:
    """The entries before the first pushed one; when there are none before it, the unpushed ones;
    when every entry is pushed (a push longer than the horizon), all of them."""
    first = next((i for i, e in enumerate(entries) if e.pushed), None)
    if first is None:
        return entries
    return entries[:first] or [e for e in entries if not e.pushed] or entries


def select_target(history: NominalHistory, mode: ExecutionMode, config: RecoveryConfig) -> RecoveryTarget | None:
    """The rollback target for `mode`, or None (EXECUTE, RESET, empty history, or REPAIR with
    no contact-free step under repair_fallback="none")."""
    mode = ExecutionMode(mode)
    target = None
    window = _before_push if config.skip_pushed else list
    if mode == ExecutionMode.RETRY:
        entries = window(history.last(config.retry_horizon))
        target = RecoveryTarget(mode, _best(entries)) if entries else None
    elif mode == ExecutionMode.REPAIR:
        entries = window(history.last(config.repair_horizon))
        free = [e for e in entries if not e.contact]
        if free:
            target = RecoveryTarget(mode, _best(free))
        elif entries and config.repair_fallback == "oldest":
            target = RecoveryTarget(mode, entries[0], fallback=True)
    return as_configured(target, config) if target is not None else None


def as_configured(target: RecoveryTarget, config: RecoveryConfig) -> RecoveryTarget:
    """`target` with the gripper command and the posture `config` asks its rollback for."""
    gripper = target.entry.gripper if config.gripper == "as-before" else None
    joints = target.entry.joints if config.posture == "joints" else None
    return RecoveryTarget(target.mode, target.entry, target.fallback, gripper, joints)

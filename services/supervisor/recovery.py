"""Recovery mechanisms (paper §III-C, SPEC §1.2): execution modes, rollback target selection on
the nominal history, and the rollback servo law.

- RETRY: the pose with the highest q_agg among the last M nominal steps.
- REPAIR: the pose with the highest q_agg among the contact-free steps of the last N (> M).
  When none of them is contact-free, `RecoveryConfig.repair_fallback` decides: "oldest" (default)
  takes the oldest step of the N, the one nearest to before contact began; "none" returns None
  so the caller chooses. The returned target says which happened (`fallback`).
- RESET and EXECUTE have no target.
Ties in q_agg go to the most recent step (the shortest rollback).

Rollback drives the end-effector to the target with OSC_POSE deltas: translation error x gain /
0.05 m, rotation error (world-frame axis-angle of R_target R_current^T, as robosuite's OSC applies
deltas) x gain / 0.5 rad, each scaled down as a vector (direction kept) to its limit; gripper -1
(open). It ends when `reached` or after `max_steps`. Rollback steps are not nominal: the caller
must not feed them to the history or the quality monitor.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass
from enum import IntEnum

import numpy as np


class ExecutionMode(IntEnum):
    """The agentic policy's action; values are the wire values of the proto enum."""

    EXECUTE = 0
    RETRY = 1
    REPAIR = 2
    RESET = 3


@dataclass(frozen=True)
class Pose:
    """End-effector position (m, world) and orientation quaternion (x, y, z, w)."""

    pos: np.ndarray
    quat: np.ndarray

    @classmethod
    def of(cls, pos, quat) -> Pose:
        return cls(np.asarray(pos, dtype=float).copy(), np.asarray(quat, dtype=float).copy())


@dataclass(frozen=True)
class HistoryEntry:
    """One nominal step as recovery sees it: the pose it reached, its q_agg, its contact flag."""

    step: int
    pose: Pose
    q_agg: float
    contact: bool


@dataclass(frozen=True)
class RecoveryConfig:
    """Rollback horizons (the paper fixes M=15, N=30) and the REPAIR fallback."""

    retry_horizon: int = 15
    """M: RETRY looks at this many most recent nominal steps."""
    repair_horizon: int = 30
    """N: REPAIR looks at this many; also the history's capacity."""
    repair_fallback: str = "oldest"
    """When no step of the N is contact-free: "oldest" (the oldest step) or "none" (no target)."""

    def __post_init__(self) -> None:
        if not 1 <= self.retry_horizon <= self.repair_horizon:
            raise ValueError(
                f"need 1 <= retry_horizon ({self.retry_horizon}) <= repair_horizon ({self.repair_horizon})"
            )
        if self.repair_fallback not in ("oldest", "none"):
            raise ValueError(f"repair_fallback={self.repair_fallback!r} must be 'oldest' or 'none'")


@dataclass(frozen=True)
class RecoveryTarget:
    """Where a rollback should go, and why this entry (`fallback`: no contact-free step existed)."""

    mode: ExecutionMode
    entry: HistoryEntry
    fallback: bool = False

    @property
    def pose(self) -> Pose:
        return self.entry.pose


class NominalHistory:
    """Ring buffer of the last `capacity` nominal steps (oldest first). Recovery steps stay out."""

    def __init__(self, capacity: int = RecoveryConfig.repair_horizon):
        if capacity < 1:
            raise ValueError(f"capacity={capacity} must be >= 1")
        self._entries: deque[HistoryEntry] = deque(maxlen=capacity)

    def append(self, step: int, eef_pos, eef_quat, q_agg: float, contact: bool) -> None:
        self._entries.append(HistoryEntry(int(step), Pose.of(eef_pos, eef_quat), float(q_agg), bool(contact)))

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


def select_target(history: NominalHistory, mode: ExecutionMode, config: RecoveryConfig) -> RecoveryTarget | None:
    """The rollback target for `mode`, or None (EXECUTE, RESET, empty history, or REPAIR with
    no contact-free step under repair_fallback="none")."""
    mode = ExecutionMode(mode)
    if mode == ExecutionMode.RETRY:
        entries = history.last(config.retry_horizon)
        return RecoveryTarget(mode, _best(entries)) if entries else None
    if mode == ExecutionMode.REPAIR:
        entries = history.last(config.repair_horizon)
        free = [e for e in entries if not e.contact]
        if free:
            return RecoveryTarget(mode, _best(free))
        if entries and config.repair_fallback == "oldest":
            return RecoveryTarget(mode, entries[0], fallback=True)
        return None
    return None


# --- rollback servo ----------------------------------------------------------------------------


@dataclass(frozen=True)
class RollbackConfig:
    """The rollback servo: gains, limits, tolerances, step budget."""

    pos_tol: float = 0.01
    """Position tolerance (m) for `reached`."""
    rot_tol: float = 0.1
    """Orientation tolerance (rad) for `reached`."""
    max_steps: int = 40
    """Step budget of one rollback (2 s at 20 Hz; the steps count toward the episode budget)."""
    position_gain: float = 0.8
    """Fraction of the remaining position error commanded per step (< 1: the OSC lags a little)."""
    rotation_gain: float = 0.8
    """Fraction of the remaining rotation error commanded per step."""
    max_translation: float = 0.8
    """Largest translation command component (0.8 x 5 cm = 4 cm per step)."""
    max_rotation: float = 1.0
    """Largest rotation command component (1.0 x 0.5 rad per step)."""
    action_scale: float = 0.05
    """Metres per unit of translational action (LIBERO OSC_POSE output_max)."""
    rotation_scale: float = 0.5
    """Radians per unit of rotational action."""
    gripper: float = -1.0
    """Gripper command during rollback (-1: open; the paper keeps it open)."""

    def __post_init__(self) -> None:
        positive = ["pos_tol", "rot_tol", "position_gain", "rotation_gain", "action_scale", "rotation_scale"]
        problems = [f"{n}={getattr(self, n)} must be > 0" for n in positive if not getattr(self, n) > 0]
        if self.max_steps < 1:
            problems.append(f"max_steps={self.max_steps} must be >= 1")
        for n in ("max_translation", "max_rotation"):
            if not 0 < getattr(self, n) <= 1:
                problems.append(f"{n}={getattr(self, n)} must be in (0, 1]")
        if not -1 <= self.gripper <= 1:
            problems.append(f"gripper={self.gripper} must be in [-1, 1]")
        if problems:
            raise ValueError("invalid RollbackConfig: " + "; ".join(problems))


def _quat_mul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton product of (x, y, z, w) quaternions."""
    ax, ay, az, aw = a
    bx, by, bz, bw = b
    return np.array(
        [
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
            aw * bw - ax * bx - ay * by - az * bz,
        ]
    )


def rotation_error(current_quat, target_quat) -> np.ndarray:
    """World-frame axis-angle vector r (|r| in [0, pi]) with R(r) R_current = R_target."""
    cur = np.asarray(current_quat, dtype=float)
    tgt = np.asarray(target_quat, dtype=float)
    cur, tgt = cur / np.linalg.norm(cur), tgt / np.linalg.norm(tgt)
    err = _quat_mul(tgt, cur * np.array([-1.0, -1.0, -1.0, 1.0]))
    if err[3] < 0:  # q and -q are the same rotation; take the short way round
        err = -err
    vec_norm = float(np.linalg.norm(err[:3]))
    if vec_norm < 1e-12:
        return np.zeros(3)
    return err[:3] / vec_norm * (2.0 * math.atan2(vec_norm, err[3]))


def _limit(vector: np.ndarray, limit: float) -> np.ndarray:
    """Scale `vector` down (direction kept) so that no component exceeds `limit`."""
    largest = float(np.max(np.abs(vector)))
    return vector * (limit / largest) if largest > limit else vector


def servo_action(pose: Pose, target: Pose, config: RollbackConfig) -> np.ndarray:
    """One OSC_POSE delta action float32[7] in [-1, 1] moving `pose` toward `target`."""
    action = np.empty(7, dtype=np.float32)
    translation = (target.pos - pose.pos) * (config.position_gain / config.action_scale)
    rotation = rotation_error(pose.quat, target.quat) * (config.rotation_gain / config.rotation_scale)
    action[:3] = _limit(translation, config.max_translation)
    action[3:6] = _limit(rotation, config.max_rotation)
    action[6] = config.gripper
    return action


def reached(pose: Pose, target: Pose, pos_tol: float, rot_tol: float) -> bool:
    """Whether `pose` is within pos_tol (m) and rot_tol (rad) of `target`."""
    if float(np.linalg.norm(target.pos - pose.pos)) > pos_tol:
        return False
    return float(np.linalg.norm(rotation_error(pose.quat, target.quat))) <= rot_tol


class Rollback:
    """One rollback in progress: `next_action(pose)` gives the next command, or None once the
    target is reached (`outcome == "reached"`) or the budget is spent (`outcome == "budget"`)."""

    def __init__(self, target: Pose, config: RollbackConfig | None = None):
        self.target, self.config = target, config or RollbackConfig()
        self.steps = 0
        self.outcome: str | None = None

    def next_action(self, pose: Pose) -> np.ndarray | None:
        cfg = self.config
        if self.outcome is not None:
            return None
        if reached(pose, self.target, cfg.pos_tol, cfg.rot_tol):
            self.outcome = "reached"
            return None
        if self.steps >= cfg.max_steps:
            self.outcome = "budget"
            return None
        self.steps += 1
        return servo_action(pose, self.target, cfg)

"""Rollback target selection on the nominal history (docs/method.md, Recovery).

- RETRY: the pose with the highest q_agg among the last M nominal steps.
- REPAIR: the pose with the highest q_agg among the contact-free steps of the last N (> M).
  When none of them is contact-free, `RecoveryConfig.repair_fallback` decides: "oldest" (default)
  takes the oldest step of the N, the one nearest to before contact began; "none" returns None
  so the caller chooses. The returned target says which happened (`fallback`).
- RESET and EXECUTE have no target.
Ties in q_agg go to the most recent step (the shortest rollback).

The servo that drives the arm to a target runs on the simulation worker (`sim_worker.rollback`).
Rollback steps are not nominal: the caller must not feed them to the history or the quality monitor.
"""
from __future__ import annotations

from collections import deque
from dataclasses import dataclass

from agentic_exec.contract import ExecutionMode, Pose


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

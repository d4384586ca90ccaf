"""The supervisor's live sessions and a bounded record of finished ones, for the gRPC servicer
(which opens and closes them) and for people and tools (which only read: the REST API).

Readers get plain dataclasses with `to_dict()` (JSON-able: modes by name, times as Unix seconds).
"""

from __future__ import annotations

import threading
from collections import deque
from dataclasses import asdict, dataclass

import numpy as np

from agentic_exec.contract import ExecutionMode
from agentic_exec.method.policies import PolicyHolder
from agentic_exec.method.session import EpisodeInfo, ReferenceCache, SessionConfig, SessionError, SupervisionSession

RECOVERY_MODES = (ExecutionMode.RETRY, ExecutionMode.REPAIR, ExecutionMode.RESET)


@dataclass(frozen=True)
class DecisionRecord:
    """One decision as people see it."""

    time: float
    nominal_step: int
    step: int
    mode: str
    q_local: float
    q_global: float
    policy_version: int
    target_fallback: bool = False

    def to_dict(self) -> dict:
        return asdict(self)


@dataclass(frozen=True)
class SessionSnapshot:
    """A session at one moment. `status`: live, finished (EpisodeEnd received), cancelled (the
    stream ended or was cancelled without EpisodeEnd) or error (a malformed message ended it).
    `quality` [(step, q_local, q_global)] per nominal step and `decisions` only when detailed."""

    episode_id: str
    task_id: str
    low_level_policy: str
    explore: bool
    status: str
    started_at: float
    ended_at: float | None
    steps: int
    nominal_steps: int
    q_local: float
    q_global: float
    decisions_made: int
    last_mode: str | None
    recoveries: dict[str, int]
    """RETRY / REPAIR / RESET decisions so far."""
    success: bool | None = None
    reason: str = ""
    policy_version: int | None = None
    """Version of the policy that made the last decision."""
    quality: list[tuple[int, float, float]] | None = None
    decisions: list[DecisionRecord] | None = None

    def to_dict(self) -> dict:
        out = asdict(self)
        if self.quality is not None:
            out["quality"] = [list(x) for x in self.quality]
        return out


@dataclass(frozen=True)
class SessionCounts:
    """Sessions since the supervisor started: `total` = live + finished + cancelled + error."""

    live: int
    total: int
    finished: int
    cancelled: int
    error: int


@dataclass(frozen=True)
class LatencyStats:
    """Decision latency (ms) from a decision step's record arriving to its Directive being ready,
    over the last `window` decisions; None before the first."""

    p50: float | None
    p99: float | None
    window: int


@dataclass(frozen=True)
class RegistryStats:
    """Counts since the supervisor started. `decisions`: per mode name, all sessions;
    successes / failures: of finished sessions (EpisodeEnd.success)."""

    decisions: dict[str, int]
    sessions: SessionCounts
    successes: int
    failures: int
    decision_latency_ms: LatencyStats

    def to_dict(self) -> dict:
        return asdict(self)


def snapshot_of(session: SupervisionSession, detailed: bool = False) -> SessionSnapshot:
    """A consistent snapshot of `session` (taken under its lock)."""
    with session.lock:
        last = session.decisions[-1] if session.decisions else None
        quality = decisions = None
        if detailed:
            quality = list(session.series)
            decisions = [
                DecisionRecord(d.time, d.nominal_step, d.step, d.mode.name, d.q_local, d.q_global, d.policy_version,
                               bool(d.target is not None and d.target.fallback))
                for d in session.decisions
            ]  # fmt: skip
        info = session.info
        return SessionSnapshot(
            episode_id=info.episode_id,
            task_id=info.task_id,
            low_level_policy=info.low_level_policy,
            explore=info.explore,
            status=session.status,
            started_at=session.started_at,
            ended_at=session.ended_at,
            steps=session.steps,
            nominal_steps=session.nominal_steps,
            q_local=float(session.q_local),
            q_global=float(session.q_global),
            decisions_made=sum(session.mode_counts.values()),
            last_mode=last.mode.name if last else None,
            recoveries={m.name: session.mode_counts[m] for m in RECOVERY_MODES},
            success=session.success,
            reason=session.reason,
            policy_version=last.policy_version if last else None,
            quality=quality,
            decisions=decisions,
        )


class SessionRegistry:
    """Live sessions by episode id, plus the last `max_finished` closed ones. Thread-safe.

    `open` creates and registers a session (SessionError for a live duplicate id); `close` ends
    it and moves it to the finished record (idempotent). Everything else only reads."""

    def __init__(
        self,
        config: SessionConfig,
        holder: PolicyHolder,
        *,
        max_finished: int = 256,
        latency_window: int = 10_000,
        episode_sink=None,
    ):
        if max_finished < 0 or latency_window < 1:
            raise ValueError(f"max_finished={max_finished} must be >= 0 and latency_window={latency_window} >= 1")
        self.config, self.holder = config, holder
        #: Called with every finished training (explore) session, e.g. to send it to the trainer;
        #: must not block (the trainer link queues).
        self.episode_sink = episode_sink
        self.references = ReferenceCache(config.references_dir, config.quality)
        self._lock = threading.Lock()
        self._live: dict[str, SupervisionSession] = {}
        self._finished: deque[SupervisionSession] = deque(maxlen=max_finished)  # in close order
        self._total = 0
        self._ended = {"finished": 0, "cancelled": 0, "error": 0}
        self._outcomes = {True: 0, False: 0}
        self._modes = dict.fromkeys(ExecutionMode, 0)
        self._latencies: deque[float] = deque(maxlen=latency_window)

    # --- the servicer's side ---------------------------------------------------------------

    def open(self, info: EpisodeInfo) -> SupervisionSession:
        """Start a session for `info`; SessionError when its episode id is live already."""
        library = self.references.get(info.low_level_policy, info.task_id)
        session = SupervisionSession(info, self.config, self.holder, library)
        with self._lock:
            if info.episode_id in self._live:
                raise SessionError(f"start: episode {info.episode_id!r} already has a live session")
            self._live[info.episode_id] = session
            self._total += 1
        return session

    def record_decision(self, mode: ExecutionMode, latency_ms: float) -> None:
        """Count a decision that was delivered (the servicer calls this as it sends a Directive)."""
        with self._lock:
            self._modes[ExecutionMode(mode)] += 1
            self._latencies.append(latency_ms)

    def close(self, session: SupervisionSession, status: str, success: bool | None = None, reason: str = "") -> None:
        """End `session` ("finished", "cancelled" or "error") and file it with the finished ones.
        A second close of the same session does nothing."""
        if status not in self._ended:
            raise ValueError(f"status {status!r} must be one of {sorted(self._ended)}")
        if not session.end(status, success if status == "finished" else None, reason):
            return
        with self._lock:
            if self._live.get(session.episode_id) is session:
                del self._live[session.episode_id]
            self._ended[status] += 1
            if status == "finished" and success is not None:
                self._outcomes[bool(success)] += 1
            self._finished.append(session)
        if status == "finished" and session.info.explore and self.episode_sink is not None:
            self.episode_sink(session)

    # --- readers -------------------------------------------------------------------------------

    def live_count(self) -> int:
        with self._lock:
            return len(self._live)

    def _all(self) -> list[SupervisionSession]:
        with self._lock:
            return list(self._live.values()) + list(reversed(self._finished))

    def snapshots(self) -> list[SessionSnapshot]:
        """Live sessions (in start order), then finished ones (most recently closed first); not detailed."""
        return [snapshot_of(s) for s in self._all()]

    def snapshot(self, episode_id: str, detailed: bool = True) -> SessionSnapshot | None:
        """The live session with this id, else the most recently closed one; None when unknown."""
        for session in self._all():
            if session.episode_id == episode_id:
                return snapshot_of(session, detailed)
        return None

    def stats(self) -> RegistryStats:
        with self._lock:
            latencies = np.fromiter(self._latencies, dtype=float)
            live, total, ended = len(self._live), self._total, dict(self._ended)
            outcomes, modes = dict(self._outcomes), {m.name: n for m, n in self._modes.items()}
        p50 = p99 = None
        if len(latencies):
            p50, p99 = (float(x) for x in np.percentile(latencies, [50, 99]))
        return RegistryStats(
            decisions=modes,
            sessions=SessionCounts(live=live, total=total, **ended),
            successes=outcomes[True],
            failures=outcomes[False],
            decision_latency_ms=LatencyStats(p50, p99, len(latencies)),
        )

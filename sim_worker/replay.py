"""A stored episode replayed through a supervision session, without simulating.

The episode file holds every control step's proprio and executed action and whether a rollback
took it; fed to a `SupervisionSession` in the order and form the worker sent them
(`sim_worker.episode.run_episode`, `supervision.reported_action`), the session's quality monitor
computes the same q_local and q_global the live supervisor did, at every nominal step, and makes
a decision at the same nominal steps. The live supervisor's choices come from the episode's
decision rows (only non-EXECUTE ones are recorded); at each of them the replayed scores are
checked against the recorded ones, so a replay with another reference library or other settings
is refused rather than silently different.

`sim_worker.teacher` (imitation data) and `experiments.quality_replay` (the evaluation's
analyses) both replay episodes through `replay_steps`.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass

import numpy as np

from agentic_exec.method.session import Decision, StepRecord, SupervisionSession
from sim_worker.supervision import reported_action

#: Rounding of the q scores in an episode's decision rows (`episode._decision_row`).
Q_TOLERANCE = 6e-5


class ReplayMismatch(ValueError):
    """The replayed session does not see what the live one saw (another library or settings)."""


@dataclass(frozen=True)
class ReplayedStep:
    """One step record fed to the session: control step `t`, whether a rollback took it, the
    session's scores after it, and the decision it triggered (None on other steps) with the live
    decision row recorded there (None: the live supervisor EXECUTEd)."""

    t: int
    recovery: bool
    q_local: float
    q_global: float
    decision: Decision | None
    live: dict | None


def records_sent(row: dict) -> int:
    """How many step records the worker sent the supervisor: none for the step that ends the
    episode (success or budget), while a RESET ends it at a decision, after its record."""
    return int(row["steps"]) - (0 if row["end_reason"] == "reset" else 1)


def replay_steps(
    row: dict, arrays, session: SupervisionSession, critic: np.ndarray | None = None
) -> Iterator[ReplayedStep]:
    """Feed episode `row`'s (its episodes.jsonl line) stored steps (`arrays`: its .npz) to
    `session`, one `ReplayedStep` per record; `critic` [records, P] goes with the records when given.
    Raises ReplayMismatch where the replayed q scores of a live decision differ from the recorded
    ones, or when a live decision is not replayed."""
    proprio, actions, contact, recovery = arrays["proprio"], arrays["actions"], arrays["contact"], arrays["recovery"]
    # a push is the one thing outside recovery that replaces the policy's action in these episodes
    commanded = arrays.get("policy_actions", actions)
    pushed = np.any(commanded != actions, axis=1) & ~recovery.astype(bool)
    taught = {d["nominal_step"]: d for d in row["decisions"]}
    for t in range(records_sent(row)):
        privileged = critic[t] if critic is not None else None
        record = StepRecord(
            t,
            proprio[t + 1],
            reported_action(actions[t]),
            bool(contact[t]),
            bool(recovery[t]),
            privileged,
            pushed=bool(pushed[t]),
        )
        decision = session.step(record)
        live = taught.pop(decision.nominal_step, None) if decision is not None else None
        if live is not None:
            seen = (decision.q_local, decision.q_global)
            if max(abs(seen[0] - live["q_local"]), abs(seen[1] - live["q_global"])) > Q_TOLERANCE:
                raise ReplayMismatch(
                    f"episode {row['episode_id']} nominal step {decision.nominal_step}: replayed q {seen}, "
                    f"live ({live['q_local']}, {live['q_global']})"
                )
        yield ReplayedStep(t, bool(recovery[t]), session.q_local, session.q_global, decision, live)
    if taught:
        raise ReplayMismatch(f"episode {row['episode_id']}: decisions at nominal steps {sorted(taught)} not replayed")

"""Degradation labels: what a supervisor's non-EXECUTE decision met, from privileged simulator
facts (the paper's Figure 6 types, labelled by hand there; docs/evaluation.md, "Degradation labels").

A label is computed afterwards, from what an episode saved: the `OracleFacts` of every step
record (`EpisodeRecord.oracle_facts`), which steps were rollbacks, the disturbance's steps and
the decision's quality scores. It reuses the oracle's detectors (`agentic_exec.method.oracle`:
`grasp_event`, `collided`, `stalled`), so a label means what the oracle would have reacted to.

The first rule that holds names the decision, in this order:

1. `transient_noise`: the disturbance is active at the decision's step, or ended at most
   `noise_after_steps` control steps before it;
2. `grasp`: a grasp event since the previous decision (K nominal steps before): a grasp that
   closed on nothing, a held object that slipped out of the closed fingers, or one let go off
   its target;
3. `collision`: the robot touched an obstacle (an object or fixture no subgoal names, not the
   table: `OracleFacts.obstacle_steps`) for `obstacle_steps` steps in a row, or the oracle's
   collision detector holds (the wrist force flag for `collision_steps` steps, holding nothing);
4. `unreachable`: a goal object is out of reach: it fell off the table;
5. `low_quality`: none of the above, and the policy is not getting anywhere: the arm stood still
   for `stall_steps` steps, or the decision's q_agg (lam q_local + (1 - lam) q_global) was below
   `low_quality`;
6. `none`: nothing the facts or the scores show.

Nothing here imports the simulator: it works on rows, and the unit tests build fact sequences.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from pydantic import Field

from agentic_exec.config import Config
from agentic_exec.contract import DECISION_INTERVAL, OracleFacts
from agentic_exec.method.oracle import OracleConfig, OracleState, collided, grasp_event, stalled
from agentic_exec.method.policies import ThresholdConfig

#: The labels, in the order the rules test them (and figures list them).
DEGRADATIONS: tuple[str, ...] = ("transient_noise", "grasp", "collision", "unreachable", "low_quality", "none")
#: How figures and tables name them.
DEGRADATION_TITLES: dict[str, str] = {
    "transient_noise": "transient noise",
    "grasp": "grasp-related",
    "collision": "collision / obstruction",
    "unreachable": "object out of reach / fallen",
    "low_quality": "persistent low quality",
    "none": "none",
}
#: A decision whose episode saved no facts (a run from before facts were kept).
UNLABELLED = "unlabelled"


class DegradationConfig(Config):
    """Constants of the labels (the oracle's detectors keep their own, `oracle`)."""

    noise_after_steps: int = Field(default=10, ge=0)
    """Control steps after the disturbance ended that still count as its transient noise (two
    decision intervals: the arm is still settling from the push)."""
    low_quality: float = ThresholdConfig().retry_below
    """q_agg below this at the decision is low quality (the threshold rule's t1)."""
    lam: float = ThresholdConfig().lam
    """lambda of q_agg = lam q_local + (1 - lam) q_global."""
    obstacle_steps: int = Field(default=3, ge=1)
    """Consecutive steps touching an obstacle that count as a collision (the facts' debounce:
    a brush for a step or two is not one)."""
    decision_interval: int = Field(default=DECISION_INTERVAL, ge=1)
    """K: nominal steps between decisions; the previous decision's facts are K nominal steps back."""
    oracle: OracleConfig = Field(default_factory=OracleConfig)
    """The oracle's detectors' constants (collision_steps, stall_steps)."""


@dataclass(frozen=True)
class DecisionFacts:
    """What one decision met: its control step, the facts then and at the previous decision
    (fresh facts for the first one), its quality scores, and the disturbance's control steps
    [start, end) (None: not disturbed)."""

    step: int
    facts: OracleFacts
    previous: OracleFacts
    q_local: float = 1.0
    q_global: float = 1.0
    disturbance: tuple[int, int] | None = None


def degradation(d: DecisionFacts, cfg: DegradationConfig | None = None) -> str:
    """The label of one decision (the module docstring's rules, first that holds)."""
    cfg = cfg or DegradationConfig()
    if d.disturbance is not None:
        start, end = d.disturbance
        if start <= d.step < end + cfg.noise_after_steps:
            return "transient_noise"
    seen = OracleState()
    seen.see(d.previous)
    if grasp_event(d.facts, seen):
        return "grasp"
    if collided(d.facts, cfg.oracle) or d.facts.obstacle_steps >= cfg.obstacle_steps:
        return "collision"
    if d.facts.fallen:
        return "unreachable"
    q_agg = cfg.lam * d.q_local + (1 - cfg.lam) * d.q_global
    if stalled(d.facts, cfg.oracle) or q_agg < cfg.low_quality:
        return "low_quality"
    return "none"


def episode_decisions(
    decisions: list[dict],
    facts_rows: np.ndarray,
    recovery: np.ndarray,
    disturbance: tuple[int, int] | None,
    cfg: DegradationConfig | None = None,
) -> list[DecisionFacts]:
    """The DecisionFacts of an episode's non-EXECUTE decisions (`EpisodeRecord.decisions` rows)
    from its saved `oracle_facts` [T, F] (row t: after control step t) and `recovery` [T] mask.

    The previous decision is the one K nominal steps before (rollback steps carry no facts and
    are skipped), the same counters the oracle compares with."""
    cfg = cfg or DegradationConfig()
    nominal = np.flatnonzero(~np.asarray(recovery[: len(facts_rows)], dtype=bool))
    out = []
    for d in decisions:
        facts = OracleFacts.from_row(facts_rows[d["step"]])
        before = d["nominal_step"] - cfg.decision_interval  # nominal steps taken at the previous decision
        previous = OracleFacts.from_row(facts_rows[nominal[before - 1]]) if before >= 1 else OracleFacts()
        out.append(
            DecisionFacts(d["step"], facts, previous, d.get("q_local", 1.0), d.get("q_global", 1.0), disturbance)
        )
    return out


def label_episode(row: dict, arrays, duration: int, cfg: DegradationConfig | None = None) -> list[str]:
    """One label per decision of an episode: `row` its episodes.jsonl line, `arrays` its .npz
    (None, or one without `oracle_facts`: every decision UNLABELLED), `duration` the
    disturbance's length in control steps."""
    decisions = row["decisions"]
    if arrays is None or "oracle_facts" not in arrays:
        return [UNLABELLED] * len(decisions)
    start = row.get("disturbed_at")
    window = (start, start + duration) if start is not None else None
    facts = episode_decisions(decisions, arrays["oracle_facts"], arrays["recovery"], window, cfg)
    return [degradation(d, cfg) for d in facts]

"""Degradation labels (agentic_exec.method.degradation) on constructed fact sequences, and
Figure 6's counts (experiments.degradations)."""

from __future__ import annotations

import numpy as np
import pytest

from agentic_exec.contract import ExecutionMode, OracleFacts
from agentic_exec.method.degradation import (
    DEGRADATIONS,
    UNLABELLED,
    DecisionFacts,
    degradation,
    episode_decisions,
    label_episode,
)
from agentic_exec.method.oracle import OraclePolicy

CALM = OracleFacts(still_steps=0, contact_steps=0)


def _at(step: int = 50, facts: OracleFacts = CALM, previous: OracleFacts = CALM, **kw) -> str:
    return degradation(DecisionFacts(step, facts, previous, **kw))


def test_each_rule_names_its_degradation():
    assert _at() == "none"
    assert _at(disturbance=(48, 53)) == "transient_noise"  # active
    assert _at(62, disturbance=(48, 53)) == "transient_noise"  # ended 9 steps before
    assert _at(63, disturbance=(48, 53)) == "none"  # ended 10 steps before: over
    assert _at(40, disturbance=(48, 53)) == "none"  # not yet
    assert _at(facts=OracleFacts(misses=1)) == "grasp"
    assert _at(facts=OracleFacts(drops=2), previous=OracleFacts(drops=1)) == "grasp"
    assert _at(facts=OracleFacts(misplaced=1)) == "grasp"
    assert _at(facts=OracleFacts(misses=1), previous=OracleFacts(misses=1)) == "none"  # an old miss
    assert _at(facts=OracleFacts(contact_steps=10)) == "collision"
    assert _at(facts=OracleFacts(contact_steps=9)) == "none"
    assert _at(facts=OracleFacts(contact_steps=30, holding=True)) == "none"  # pressing what it holds
    assert _at(facts=OracleFacts(obstacle_steps=3, holding=True)) == "collision"  # touching a fixture
    assert _at(facts=OracleFacts(obstacle_steps=2)) == "none"
    assert _at(facts=OracleFacts(fallen=True)) == "unreachable"
    assert _at(facts=OracleFacts(still_steps=30)) == "low_quality"
    assert _at(q_local=0.4, q_global=0.8) == "low_quality"  # q_agg 0.6 < 0.65
    assert _at(q_local=0.5, q_global=0.8) == "none"  # q_agg 0.65


def test_a_row_saved_before_obstacle_steps_existed_still_reads():
    old = OracleFacts(misses=2).to_row()[:10]  # 10 columns, as files had them
    assert OracleFacts.from_row(old) == OracleFacts(misses=2)
    before_pushes = OracleFacts(misses=2, obstacle_steps=3).to_row()[:11]  # and 11, before the push facts
    assert OracleFacts.from_row(before_pushes) == OracleFacts(misses=2, obstacle_steps=3)
    with pytest.raises(ValueError):
        OracleFacts.from_row([0] * (len(OracleFacts().to_row()) + 1))


def test_the_first_rule_that_holds_wins():
    everything = OracleFacts(misses=1, contact_steps=20, fallen=True, still_steps=40)
    assert _at(facts=everything, disturbance=(45, 50)) == "transient_noise"
    assert _at(facts=everything) == "grasp"
    assert _at(facts=OracleFacts(contact_steps=20, fallen=True, still_steps=40)) == "collision"
    assert _at(facts=OracleFacts(fallen=True, still_steps=40)) == "unreachable"


def test_labels_name_what_the_oracle_reacts_to():
    """One implementation: where the oracle RETRYs for a miss, REPAIRs for a drop or a collision,
    RETRYs for a stall, or RESETs for a fallen object, the label is grasp, collision,
    low_quality, unreachable (out of the disturbance)."""
    cases = [
        (OracleFacts(misses=1), ExecutionMode.RETRY, "grasp"),
        (OracleFacts(drops=1), ExecutionMode.REPAIR, "grasp"),
        (OracleFacts(contact_steps=12), ExecutionMode.REPAIR, "collision"),
        (OracleFacts(still_steps=31), ExecutionMode.RETRY, "low_quality"),
        (OracleFacts(fallen=True), ExecutionMode.RESET, "unreachable"),
    ]
    for facts, mode, label in cases:
        policy = OraclePolicy()
        chosen, _, _ = policy.act(None, False, None, policy.new_state(), oracle=facts)
        assert (chosen, _at(facts=facts, q_local=1.0, q_global=1.0)) == (mode, label)


def _rows(n: int, misses_from: dict[int, int], rollback: range = range(0)) -> tuple[np.ndarray, np.ndarray]:
    """n steps of facts: `misses` rises to v at step k for each k: v; rollback steps are zero rows."""
    rows, misses = [], 0
    for t in range(n):
        misses = misses_from.get(t, misses)
        rows.append(OracleFacts().to_row() if t in rollback else OracleFacts(misses=misses).to_row())
    recovery = np.array([t in rollback for t in range(n)])
    return np.stack(rows), recovery


def test_the_previous_decision_is_k_nominal_steps_back_past_a_rollback():
    """A miss at step 3, a decision at nominal step 5 (step 4) that RETRYs, a rollback on steps
    5-9, decisions at nominal steps 10 (step 14) and 15 (step 19); a second miss at step 17.
    The miss is new at nominal 5, old at 10 (the decision at 5 saw it; the rollback's zero rows
    are not the previous decision), and the second one is new at 15."""
    facts, recovery = _rows(25, {3: 1, 17: 2}, rollback=range(5, 10))
    decisions = [
        {"step": 4, "nominal_step": 5, "mode": "RETRY"},
        {"step": 14, "nominal_step": 10, "mode": "RETRY"},
        {"step": 19, "nominal_step": 15, "mode": "RETRY"},
    ]
    found = episode_decisions(decisions, facts, recovery, None)
    assert [d.previous.misses for d in found] == [0, 1, 1]
    assert [d.facts.misses for d in found] == [1, 1, 2]
    assert [degradation(d) for d in found] == ["grasp", "none", "grasp"]


def test_an_episode_is_labelled_from_its_saved_arrays_or_marked_unlabelled():
    facts, recovery = _rows(30, {3: 1})
    row = {
        "disturbed_at": 5,
        "decisions": [
            {"step": 4, "nominal_step": 5, "mode": "RETRY", "q_local": 0.9, "q_global": 0.9},
            {"step": 14, "nominal_step": 15, "mode": "REPAIR", "q_local": 0.9, "q_global": 0.9},
            {"step": 24, "nominal_step": 25, "mode": "RESET", "q_local": 0.2, "q_global": 0.9},
        ],
    }
    arrays = {"oracle_facts": facts, "recovery": recovery}
    assert label_episode(row, arrays, duration=5) == ["grasp", "transient_noise", "low_quality"]
    assert label_episode({**row, "disturbed_at": None}, arrays, duration=5) == ["grasp", "none", "low_quality"]
    assert label_episode(row, None, duration=5) == [UNLABELLED] * 3
    assert label_episode(row, {"recovery": recovery}, duration=5) == [UNLABELLED] * 3


def test_figure_six_counts_every_decision_once_per_type_and_mode(tmp_path):
    from experiments.degradations import distribution, write

    labels = [
        {"frozen": "f", "setting": "s", "supervisor": "oracle", "mode": "RETRY", "degradation": "grasp"},
        {"frozen": "f", "setting": "s", "supervisor": "oracle", "mode": "RETRY", "degradation": "grasp"},
        {"frozen": "f", "setting": "d", "supervisor": "oracle", "mode": "REPAIR", "degradation": "transient_noise"},
        {"frozen": "f", "setting": "d", "supervisor": "threshold", "mode": "RESET", "degradation": "none"},
    ]
    data = distribution(labels)
    assert data["pooled"]["oracle"]["grasp"] == {"RETRY": 2, "REPAIR": 0, "RESET": 0}
    assert data["pooled"]["oracle"]["transient_noise"]["REPAIR"] == 1
    assert data["pooled"]["threshold"]["none"]["RESET"] == 1
    assert list(data["pooled"]["oracle"]) == list(DEGRADATIONS)  # no unlabelled column without one
    assert [(g["setting"], g["supervisor"]) for g in data["by_group"]] == [
        ("s", "oracle"),
        ("d", "oracle"),
        ("d", "threshold"),
    ]
    assert sum(sum(m.values()) for g in data["by_group"] for m in g["counts"].values()) == 4
    write(labels, tmp_path)
    assert (tmp_path / "figure6.png").stat().st_size > 0
    assert len((tmp_path / "labels.jsonl").read_text().splitlines()) == 4


@pytest.mark.parametrize("noise_after", [0, 3])
def test_noise_after_steps_sets_how_long_a_push_counts(noise_after):
    from agentic_exec.method.degradation import DegradationConfig

    cfg = DegradationConfig(noise_after_steps=noise_after)
    d = DecisionFacts(12, CALM, CALM, disturbance=(5, 10))
    assert (degradation(d, cfg) == "transient_noise") == (noise_after == 3)

"""The statistics of the evaluation's analyses (experiments/analyses.py) on small constructed
episodes whose answers are known: percentile bands over normalised time (Figure 3), a Table III
row, a Table IV row and their pooling, the decision points of Figure 7."""

from __future__ import annotations

import numpy as np
import pytest

from experiments import analyses
from experiments.quality_replay import EpisodeScores


def episode(eid="e", success=True, steps=20, q_local=(), q_global=None, t=None, decisions=(), recoveries=0):
    q_local = np.asarray(q_local, dtype=float)
    q_global = np.ones_like(q_local) if q_global is None else np.asarray(q_global, dtype=float)
    t = np.arange(len(q_local)) if t is None else np.asarray(t)
    rows = [{"nominal_step": n, "step": n - 1, "mode": m, "q_local": 0.0, "q_global": 0.0} for n, m in decisions]
    return EpisodeScores(eid, success, steps, t, q_local, q_global, rows, recoveries)


def test_the_percentile_band_is_the_median_and_the_5th_and_95th_percentiles_at_every_point():
    curves = np.repeat(np.arange(101.0)[:, None], 3, axis=1)  # 101 episodes, values 0..100 at each point
    band = analyses.percentile_band(curves)
    assert band["median"] == [50.0] * 3 and band["low"] == [5.0] * 3 and band["high"] == [95.0] * 3
    two = analyses.percentile_band(np.array([[0.0, 1.0], [10.0, 1.0]]))  # linear between order statistics
    assert two["median"] == [5.0, 1.0] and two["low"] == pytest.approx([0.5, 1.0]) and two["high"] == [9.5, 1.0]
    assert analyses.percentile_band(np.empty((0, 5))) is None


def test_scores_are_resampled_on_normalised_time_and_hold_through_a_rollback():
    # 10 control steps; nominal steps at control steps 1, 3, 5 (the others were a rollback)
    e = episode(steps=10, q_local=[1.0, 0.5, 0.0], t=[1, 3, 5])
    np.testing.assert_allclose(analyses.normalised_time(e), [0.2, 0.4, 0.6])
    np.testing.assert_allclose(analyses.resample(e, "q_local", np.array([0.0, 0.3, 0.5, 1.0])), [1.0, 0.75, 0.25, 0.0])


def test_figure_three_bands_successful_and_failed_episodes_apart():
    wins = [episode(f"w{i}", True, 4, [1.0, 0.9, 0.8, 0.8 + 0.01 * i]) for i in range(3)]
    fails = [episode("f", False, 4, [1.0, 0.5, 0.2, 0.1])]
    data = analyses.score_bands(wins + fails, points=5)
    assert data["time"] == [0.0, 0.25, 0.5, 0.75, 1.0]
    assert data["success"]["episodes"] == 3 and data["failure"]["episodes"] == 1
    assert data["failure"]["q_local"]["median"] == pytest.approx([1.0, 1.0, 0.5, 0.2, 0.1])
    assert data["success"]["q_local"]["median"][-1] == pytest.approx(0.81)
    assert data["success"]["q_local"]["low"][-1] == pytest.approx(0.801)  # 5th percentile of .80, .81, .82
    assert data["success"]["q_global"]["median"] == [1.0] * 5


def test_a_table_three_row_is_the_change_a_fixed_number_of_nominal_steps_after_each_decision():
    q_local = 0.1 * np.arange(20)
    q_global = np.full(20, 0.5)
    q_global[[12, 14, 17]] = [0.7, 0.6, 0.5]  # RETRY at 10: 0.5 -> 0.7; RETRY at 15: 0.6 -> 0.5
    e = episode(
        q_local=q_local, q_global=q_global, decisions=[(5, "EXECUTE"), (10, "RETRY"), (15, "RETRY"), (20, "RESET")]
    )
    rows = {r["mode"]: r for r in analyses.delta_rows([e], steps=3)}
    retry = rows["RETRY"]
    assert retry["decisions"] == retry["measured"] == 2
    assert retry["dq_local_mean"] == pytest.approx(0.3) and retry["dq_local_std"] == pytest.approx(0.0, abs=1e-12)
    assert retry["dq_global_mean"] == pytest.approx(0.05)
    assert retry["dq_global_std"] == pytest.approx(np.std([0.2, -0.1], ddof=1))
    assert retry["p_dq_global_positive"] == 0.5
    execute = rows["EXECUTE"]  # one decision: a mean, no sample std
    assert execute["measured"] == 1 and execute["dq_global_mean"] == 0.0 and execute["dq_local_std"] is None
    assert execute["p_dq_global_positive"] == 0.0  # no change is no gain
    reset = rows["RESET"]  # the episode ends at it: counted, not measured
    assert (reset["decisions"], reset["measured"], reset["dq_local_mean"], reset["p_dq_global_positive"]) == (
        1,
        0,
        None,
        None,
    )
    assert rows["REPAIR"]["decisions"] == 0


def test_table_three_pools_the_groups_of_each_supervisor():
    e = episode(q_local=0.1 * np.arange(8), decisions=[(2, "RETRY")])
    groups = {("f", "standard", "rule"): [e], ("f", "disturbance", "rule"): [e], ("f", "standard", "other"): []}
    table = analyses.table_three(groups, steps=2)
    assert list(table["pooled"]) == ["rule", "other"] and len(table["by_group"]) == 3
    pooled = {r["mode"]: r for r in table["pooled"]["rule"]}
    assert pooled["RETRY"]["measured"] == 2 and pooled["RETRY"]["dq_local_mean"] == pytest.approx(0.2)


def test_a_table_four_row_pairs_successes_with_and_without_the_supervisor():
    base = [
        episode("a", True, 100),
        episode("b", True, 80),
        episode("c", False, 220),
        episode("d", False, 220),
        episode("x", True, 50),  # not run with the supervisor: no pair
    ]
    sup = [
        episode("a", True, 130, recoveries=2),
        episode("b", True, 80),
        episode("c", True, 150, recoveries=1),  # rescued
        episode("d", False, 200, recoveries=3),
    ]
    row = analyses.recovery_row(analyses.paired(base, sup))
    assert (row["episodes"], row["successes"], row["successes_without"], row["both"], row["rescued"]) == (4, 3, 2, 2, 1)
    assert row["recoveries_per_success"] == pytest.approx(1.0)  # (2 + 0 + 1) / 3
    assert row["recoveries_per_both"] == pytest.approx(1.0)  # (2 + 0) / 2
    assert row["steps_per_success"] == pytest.approx(120.0) and row["steps_per_success_without"] == pytest.approx(90.0)
    assert (row["steps_without"], row["steps_with"]) == (90.0, 105.0)
    assert row["steps_increase_mean"] == 15.0 and row["steps_increase_std"] == pytest.approx(np.std([30, 0], ddof=1))
    assert row["relative_increase"] == pytest.approx(15 / 90)


def test_table_four_pairs_within_each_setting_and_pools_the_pairs():
    """The same episode ids recur in every setting; a pair never crosses settings."""
    groups = {
        ("f", "standard", "always-execute"): [episode("a", True, 100)],
        ("f", "standard", "rule"): [episode("a", True, 110, recoveries=1)],
        ("f", "disturbance", "always-execute"): [episode("a", True, 60)],
        ("f", "disturbance", "rule"): [episode("a", True, 60)],
    }
    table = analyses.table_four(groups)
    assert [(g["setting"], g["steps_increase_mean"]) for g in table["by_group"]] == [
        ("standard", 10.0),
        ("disturbance", 0.0),
    ]
    pooled = table["pooled"]["rule"]
    assert pooled["both"] == 2 and pooled["steps_increase_mean"] == 5.0 and pooled["recoveries_per_success"] == 0.5
    assert "always-execute" not in table["pooled"]
    text = analyses.table_four_markdown(table)
    assert "| rule | 2/2 (2) | 0.50 | 85.0 (80.0) | 2 | 0.50 | 80.0 | 85.0 | +5.0 ± 7.1 | +6.2% | 0 |" in text


def test_figure_seven_places_every_decision_by_mode():
    e = EpisodeScores(
        "e",
        True,
        10,
        np.arange(10),
        np.ones(10),
        np.ones(10),
        [
            {"nominal_step": 5, "step": 4, "mode": "EXECUTE", "q_local": 0.912345, "q_global": 0.5},
            {"nominal_step": 10, "step": 9, "mode": "REPAIR", "q_local": 0.3, "q_global": 0.2},
        ],
    )
    data = analyses.figure_seven({("f", "standard", "rule"): [e]})
    assert data["pooled"]["rule"] == {"EXECUTE": [[0.9123, 0.5]], "RETRY": [], "REPAIR": [[0.3, 0.2]], "RESET": []}

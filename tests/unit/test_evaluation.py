"""Paired evaluation statistics: Wilson intervals, the paired difference and its interval, and
the comparison rows built from episode logs."""

from __future__ import annotations

import pytest

from experiments.evaluation import compare, paired_difference, wilson_interval


def test_wilson_interval_matches_the_textbook_values_and_stays_inside_0_1():
    lo, hi = wilson_interval(35, 50)
    assert lo == pytest.approx(0.5625, abs=1e-4) and hi == pytest.approx(0.8090, abs=1e-4)
    assert wilson_interval(0, 10)[0] == 0.0 and wilson_interval(10, 10)[1] == pytest.approx(1.0)
    assert wilson_interval(0, 0) == (0.0, 1.0)
    for n in range(1, 120):  # the bounds hold the rate itself, to the last bit (0/50 once gave 7e-18)
        for k in (0, n):
            lo, hi = wilson_interval(k, n)
            assert lo <= k / n <= hi


def test_the_success_plot_draws_a_rate_of_zero(tmp_path):
    from experiments.evaluation import plot_comparison

    rows = [
        {"setting": "disturbance", "policy": "threshold", "rate": 0.0, "ci": list(wilson_interval(0, 50))},
        {"setting": "disturbance", "policy": "always-execute", "rate": 1.0, "ci": list(wilson_interval(50, 50))},
    ]
    plot_comparison(rows, tmp_path / "success.png", "a rate of 0")
    assert (tmp_path / "success.png").stat().st_size > 0


def test_paired_difference_counts_only_discordant_pairs_and_never_collapses():
    a = [True] * 6 + [False] * 4
    b = [True] * 4 + [False] * 6
    mean, lo, hi = paired_difference(a, b)
    assert mean == pytest.approx(0.2) and lo < 0.2 < hi
    same = [True, False] * 5
    mean, lo, hi = paired_difference(same, same)
    assert mean == 0.0 and lo < -0.1 and hi > 0.1  # ten equal pairs do not prove equality
    with pytest.raises(ValueError):
        paired_difference([True], [True, False])


def _row(i: int, success: bool) -> dict:
    return {
        "episode_id": f"e{i}",
        "success": success,
        "steps": 100,
        "recoveries": {"RETRY": 1, "REPAIR": 0, "RESET": 0},
    }


def test_compare_pairs_episodes_by_id_and_keeps_only_common_ones():
    results = {
        "standard": {
            "learned": [_row(i, i < 8) for i in range(10)],
            "always-execute": [_row(i, i < 5) for i in range(9)],  # e9 never finished
        }
    }
    rows = {r["policy"]: r for r in compare(results)}
    assert rows["learned"]["episodes"] == 9 and rows["learned"]["successes"] == 8
    assert rows["learned"]["delta"] == pytest.approx(3 / 9) and "delta" not in rows["always-execute"]
    assert rows["learned"]["recoveries"]["RETRY"] == 9


def test_verdicts_say_plainly_whether_the_gain_is_outside_its_interval():
    from experiments.evaluation import verdicts

    rows = [
        {"setting": "disturbance", "policy": "always-execute", "recoveries": {"RETRY": 0, "REPAIR": 0, "RESET": 0}},
        {
            "setting": "disturbance",
            "policy": "learned",
            "episodes": 50,
            "delta": 0.2,
            "delta_ci": [0.05, 0.34],
            "recoveries": {"RETRY": 12, "REPAIR": 3, "RESET": 0},
        },
        {
            "setting": "standard",
            "policy": "learned",
            "episodes": 50,
            "delta": 0.02,
            "delta_ci": [-0.06, 0.1],
            "recoveries": {"RETRY": 0, "REPAIR": 0, "RESET": 0},
        },
    ]
    first, second = verdicts(rows)
    assert first.startswith("disturbance: learned vs. always-execute: a gain (+20.0 pts [+5.0, +34.0]")
    assert "the interval excludes zero" in first and "12 RETRY, 3 REPAIR" in first
    assert "no difference shown" in second and "EXECUTE only" in second


def _episode(i: int, success: bool, failure: str = "", retry: int = 0, repair: int = 0) -> dict:
    return {
        "episode_id": f"e{i}",
        "success": success,
        "failure": "" if success else failure,
        "steps": 100,
        "recoveries": {"RETRY": retry, "REPAIR": repair, "RESET": 0},
    }


def test_modes_by_outcome_counts_interventions_and_wins_by_the_baselines_ending():
    from experiments.evaluation import modes_by_outcome, modes_table

    baseline = [_episode(0, True), _episode(1, False, "misplaced"), _episode(2, False, "misplaced"),
                _episode(3, False, "dropped"), _episode(4, False, "budget")]  # fmt: skip
    learned = [_episode(0, False, "budget", retry=1), _episode(1, True, retry=2),
               _episode(2, False, "misplaced", repair=1), _episode(3, False, "dropped"),
               _episode(9, True, retry=5)]  # fmt: skip
    rows = modes_by_outcome({"disturbance": {"always-execute": baseline, "learned": learned}})
    assert [(r["kind"], r["episodes"]) for r in rows] == [("success", 1), ("dropped", 1), ("misplaced", 2)]
    misplaced = rows[2]["policies"]["learned"]
    assert misplaced == {"RETRY": 2, "REPAIR": 1, "RESET": 0, "won": 1, "lost": 0}
    assert rows[0]["policies"]["learned"] == {"RETRY": 1, "REPAIR": 0, "RESET": 0, "won": 0, "lost": 1}
    assert modes_table(rows, "t").row_count == 3


def _task_row(task: int, i: int, success: bool) -> dict:
    return {**_row(i, success), "episode_id": f"libero_spatial/{task}/{i}", "task_index": task}


def test_several_tasks_give_a_row_per_task_and_a_pooled_one_paired_episode_by_episode():
    from experiments.evaluation import POOLED, compare_tasks, comparison_table, task_groups, verdicts

    learned = [_task_row(0, i, i < 6) for i in range(10)] + [_task_row(3, i, i < 2) for i in range(10)]
    always = [_task_row(0, i, i < 3) for i in range(10)] + [_task_row(3, i, i < 2) for i in range(10)]
    rows = compare_tasks({"disturbance": {"learned": learned, "always-execute": always}}, [0, 3])
    by = {(r["task"], r["policy"]): r for r in rows}
    assert [r["task"] for r in rows] == [0, 0, 3, 3, POOLED, POOLED]
    assert by[(0, "learned")]["delta"] == pytest.approx(0.3) and by[(3, "learned")]["delta"] == 0.0
    pooled = by[(POOLED, "learned")]
    assert pooled["episodes"] == 20 and pooled["successes"] == 8 and pooled["delta"] == pytest.approx(0.15)
    mean, lo, hi = paired_difference([r["success"] for r in learned], [r["success"] for r in always])
    assert pooled["delta_ci"] == [lo, hi] and pooled["ci"] == list(wilson_interval(8, 20))
    lines = verdicts(rows)
    assert len(lines) == 3 and lines[0].startswith("task 0, disturbance:") and "pooled over the tasks" in lines[2]
    assert comparison_table(rows, "t").columns[0].header == "task"
    bars, (width, _) = task_groups(rows)
    assert [b["setting"] for b in bars[::2]] == ["disturbance\ntask 0", "disturbance\ntask 3", "disturbance\npooled"]
    # One task: the rows as before, with its index
    (one,) = [r for r in compare_tasks({"standard": {"learned": learned[:10]}}, [0])]
    assert one["task"] == 0 and task_groups([one])[0] == [one]

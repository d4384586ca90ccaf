"""Learning curves over seeds (experiments/learning_curves.py) and the running mean they use."""

from __future__ import annotations

import json

import numpy as np
import pytest

from experiments.evaluation import running_mean
from experiments.learning_curves import band, main, t95


def test_running_mean_skips_missing_points():
    y = np.array([1.0, np.nan, 3.0, 5.0])
    np.testing.assert_allclose(running_mean(y, 2), [1.0, 1.0, 3.0, 4.0])
    assert np.isnan(running_mean(np.array([np.nan]), 3)[0])


def test_band_is_the_t_interval_of_the_mean_across_seeds():
    x = np.array([0.0, 10.0])
    curves = [(x, np.array([0.0, 1.0])), (x, np.array([0.2, 1.2])), (x, np.array([0.4, 1.4]))]
    grid, mean, lo, hi = band(curves, points=3)
    np.testing.assert_allclose(grid, [0, 5, 10])
    np.testing.assert_allclose(mean, [0.2, 0.7, 1.2])
    half = t95(2) * 0.2 / np.sqrt(3)
    np.testing.assert_allclose(hi - mean, half) and np.testing.assert_allclose(mean - lo, half)
    assert t95(2) == pytest.approx(4.303) and t95(100) == 1.96


def test_the_command_draws_configurations_and_names_a_missing_run(tmp_path, capsys):
    for seed in range(2):
        run = tmp_path / f"run{seed}" / "checkpoints"
        run.mkdir(parents=True)
        rows = [{"decisions": 100 * i, "charts/success_rate": 0.1 * i + 0.05 * seed} for i in range(1, 8)]
        (run / "metrics.jsonl").write_text("\n".join(map(json.dumps, rows)))
    out = tmp_path / "curves.png"
    assert main([f"a={tmp_path / 'run0'},{tmp_path / 'run1'}", "--out", str(out)]) == 0
    assert out.stat().st_size > 0
    assert main([f"b={tmp_path / 'nothing'}", "--out", str(out)]) == 2
    assert "not found" in capsys.readouterr().err


def test_the_greedy_evaluations_are_a_curve_of_their_own(tmp_path, capsys):
    """A DAgger run's metrics.jsonl mixes training rows and its rounds' greedy evaluations; each
    key draws from the rows that carry it."""
    from experiments.learning_curves import run_curve

    run = tmp_path / "run" / "checkpoints"
    run.mkdir(parents=True)
    rows = []
    for i in range(1, 4):
        rows.append({"decisions": 1000 * i, "phase": "dagger-eval", "eval/success_rate": 0.2 * i})
        rows.append({"decisions": 1000 * i, "phase": "dagger", "charts/success_rate": 0.5})
    (run / "metrics.jsonl").write_text("\n".join(map(json.dumps, rows)))
    x, y = run_curve(tmp_path / "run", "eval/success_rate", window=1)
    np.testing.assert_allclose(x, [1000, 2000, 3000]) and np.testing.assert_allclose(y, [0.2, 0.4, 0.6])
    x, y = run_curve(tmp_path / "run", "charts/success_rate", window=1)
    np.testing.assert_allclose(y, [0.5, 0.5, 0.5])
    out = tmp_path / "curves.png"
    assert main([f"a={tmp_path / 'run'}", "--out", str(out), "--key", "eval/success_rate", "--reference", "b=0.3"]) == 0
    assert out.stat().st_size > 0
    assert main([f"a={tmp_path / 'run'}", "--out", str(out), "--key", "no/such"]) == 2
    assert "no 'no/such' rows" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main([f"a={tmp_path / 'run'}", "--out", str(out), "--reference", "b=high"])

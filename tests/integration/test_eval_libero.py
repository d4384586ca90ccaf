"""`agentic-exec eval` on real LIBERO episodes, tiny: one task, two episodes of 40 steps, both
settings, always-execute and the oracle. It is stopped after three episodes and resumed: the
finished episodes are not run again, and the tables, labels and analyses cover all of them; the
report rebuilt from the run directory is the same.

Slow: each rollout builds a LIBERO env (~5 s) and runs its episodes (~1 s each at 40 steps).
"""

from __future__ import annotations

import csv
import json

import numpy as np
import pytest

pytestmark = pytest.mark.slow


def test_eval_stops_resumes_and_writes_table_one_and_figure_six(tmp_path):
    from experiments.eval_report import run_eval
    from experiments.grid import EvalConfig, FrozenPolicy, cell_dir
    from sim_worker.run_dir import RunDir

    cfg = EvalConfig(
        frozen=[FrozenPolicy.parse("nr=scripted,recover=false")],
        suites=["libero_spatial"],
        tasks="0",
        episodes=2,
        supervisors=["always-execute", "oracle"],
        max_steps=40,
        workers=0,
        run_dir=tmp_path / "run",
    )
    finished = []
    first = run_eval(cfg, progress=False, until=lambda: finished.append(1) or len(finished) >= 3)
    assert not first["complete"]
    logs = sorted(cfg.run_dir.rglob("episodes.jsonl"))
    before = {p: p.read_text() for p in logs}
    assert sum(len(t.splitlines()) for t in before.values()) == 3

    again = run_eval(cfg, progress=False)
    assert again["complete"]
    for path, text in before.items():  # finished episodes kept as they were, not run again
        assert path.read_text().startswith(text)
    cells = [cell_dir(cfg.run_dir, "nr", s, sup, "libero_spatial") for s in cfg.settings for sup in cfg.supervisors]
    rows = {c: [json.loads(line) for line in (c / "episodes.jsonl").read_text().splitlines()] for c in cells}
    assert all(len(r) == 2 for r in rows.values())
    assert sum(len(r) for r in rows.values()) == 8  # 3 + 5: nothing ran twice

    # Every supervisor ran the same episodes; the facts were saved with them.
    for setting in cfg.settings:
        a, o = (cell_dir(cfg.run_dir, "nr", setting, sup, "libero_spatial") for sup in cfg.supervisors)
        assert {r["episode_id"] for r in rows[a]} == {r["episode_id"] for r in rows[o]}
        for r in rows[o]:
            with np.load(RunDir(o).episode_file(r)) as z:
                assert z["oracle_facts"].shape[0] == r["steps"] - (r["end_reason"] != "reset")

    table = json.loads((cfg.run_dir / "table1.json").read_text())
    suite_rows = [r for r in table["rows"] if r["task"] == "all"]
    assert [(r["setting"], r["supervisor"]) for r in suite_rows] == [
        (s, p) for s in cfg.settings for p in cfg.supervisors
    ]
    for r in suite_rows:
        cell = cell_dir(cfg.run_dir, "nr", r["setting"], r["supervisor"], "libero_spatial")
        assert r["episodes"] == 2 and r["successes"] == sum(x["success"] for x in rows[cell])
        if r["supervisor"] == "oracle":
            base = next(b for b in suite_rows if b["setting"] == r["setting"] and b["supervisor"] == "always-execute")
            assert r["delta"] == pytest.approx(r["rate"] - base["rate"])
            assert r["delta_ci"][0] <= r["delta"] <= r["delta_ci"][1]
    assert {a["suite"]: a["paper_delta"] for a in table["averages"] if a["setting"] == "disturbance"} == {
        "libero_spatial": 25.7
    }
    text = (cfg.run_dir / "table1.md").read_text()
    assert "| libero_spatial/0 |" in text and "+25.7" in text and "--max-steps 40" in text
    with (cfg.run_dir / "table1.csv").open() as f:
        assert len(list(csv.DictReader(f))) == 2 * 2 * 2  # settings x (suite, task 0) x supervisors

    # One label per non-EXECUTE decision, and Figure 6 counts exactly those.
    decisions = sum(len(r["decisions"]) for c, eps in rows.items() if "oracle" in c.parts for r in eps)
    labels = [json.loads(line) for line in (cfg.run_dir / "labels.jsonl").read_text().splitlines()]
    assert len(labels) == again["labels"] == decisions
    assert all(lab["degradation"] != "unlabelled" for lab in labels)
    figure = json.loads((cfg.run_dir / "figure6.json").read_text())
    pooled = figure["pooled"].get("oracle", {})
    assert sum(sum(m.values()) for m in pooled.values()) == decisions
    assert (cfg.run_dir / "figure6.png").stat().st_size > 0

    # The report comes from the run directory alone: rebuilt from its stored config and episodes.
    from experiments.eval_report import write_report
    from experiments.grid import read_config

    analyses = {
        name: (cfg.run_dir / name).read_text()
        for name in ("table3.json", "table4.json", "figure3.json", "figure7.json")
    }
    rebuilt = write_report(read_config(cfg.run_dir))
    assert rebuilt["table"]["rows"] == table["rows"] and rebuilt["labels"] == len(labels)
    assert {name: (cfg.run_dir / name).read_text() for name in analyses} == analyses
    assert rebuilt["episodes_without_file"] == 0 and (cfg.run_dir / "report.html").stat().st_size > 0

    # The q scores were replayed from the stored steps (checked against every recorded decision):
    # every decision of every episode is in Figure 7, the oracle's recoveries among them.
    figure7 = json.loads((cfg.run_dir / "figure7.json").read_text())["pooled"]
    recoveries = sum(len(figure7["oracle"][m]) for m in ("RETRY", "REPAIR", "RESET"))
    assert recoveries == decisions and len(figure7["always-execute"]["EXECUTE"]) > 0

    # Another grid takes this one's cells (`--adopt RUN_DIR`): nothing is simulated again, the
    # table is the same, and the episodes are this run's.
    merged_cfg = cfg.replace(run_dir=tmp_path / "merged", adopt=[cfg.run_dir])
    merged = run_eval(merged_cfg, progress=False, until=lambda: pytest.fail("an adopted episode ran again"))
    assert merged["complete"] and len(merged["adopted"]) == len(cells)
    assert merged["table"]["rows"] == table["rows"]

"""`agentic-exec report RUN_DIR` rebuilds an eval run's report from its stored files alone, the
same as the one `eval` wrote, and answers a wrong directory with one line and exit status 2.

The run is made without LIBERO: supervised episodes of the fake point environment, each with a
real supervision session, written through the project's own writers (EpisodeRecord.save and
episodes.jsonl lines) into the cells of an EvalConfig, with training logs for Figure 5."""

from __future__ import annotations

import json
import re

import pytest

from agentic_exec.contract import ExecutionMode as M
from experiments.grid import EvalConfig, FrozenPolicy, cell_dir, write_config

#: What each supervisor of the fake run does at its decisions.
MODES = {"always-execute": [], "threshold": [M.EXECUTE, M.RETRY, M.EXECUTE, M.REPAIR]}
REPORT_FILES = (
    ["table1.md", "table1.csv", "table1.json", "labels.jsonl", "figure6.json", "figure6.png"]
    + [f"{name}.{ext}" for name in ("table3", "table4") for ext in ("md", "json")]
    + [f"figure{n}.{ext}" for n in (3, 5, 7) for ext in ("png", "json")]
    + ["report.html"]
)
GENERATED = re.compile(r"\d{4}-\d\d-\d\d \d\d:\d\d UTC")


def fake_eval_run(tmp_path) -> EvalConfig:
    from agentic_exec.suites import init_state_of
    from sim_worker.disturbance import DisturbanceConfig
    from sim_worker.episode import EpisodeSpec, episode_seed, run_episode
    from sim_worker.run_dir import RunDir
    from tests.fakes import ChunkPolicy, PointEnv, ScriptedModes, SessionLink

    runs = []
    for seed in range(2):
        run = tmp_path / f"train-s{seed}"
        (run / "checkpoints").mkdir(parents=True)
        rows = [
            {"decisions": 100 * i, "charts/success_rate": 0.1 * i + 0.05 * seed, "charts/episode_return": i - seed}
            for i in range(1, 6)
        ]
        (run / "checkpoints" / "metrics.jsonl").write_text("\n".join(map(json.dumps, rows)))
        runs.append(str(run))
    cfg = EvalConfig(
        frozen=[FrozenPolicy.parse("fake=scripted")],
        suites=["libero_spatial"],
        tasks="0",
        episodes=3,
        settings=["standard"],
        supervisors=["always-execute", "threshold"],
        training=["two seeds=" + ",".join(runs)],
        run_dir=tmp_path / "eval",
    )
    write_config(cfg)
    for supervisor, modes in zip(cfg.supervisors, MODES.values(), strict=True):
        cell = RunDir(cell_dir(cfg.run_dir, "fake", "standard", supervisor, "libero_spatial")).create()
        with cell.episodes_log.open("w") as log:
            for e, goal_x in enumerate((0.3, 0.45, 2.0)):  # the last one runs out of steps
                spec = EpisodeSpec(
                    "libero_spatial", 0, init_state_of(e), episode_seed(cfg.seed, "libero_spatial", 0, e)
                )
                env, policy = PointEnv(max_steps=80, goal_x=goal_x), ChunkPolicy(0.2 + 0.1 * e)
                record = run_episode(env, policy, spec, DisturbanceConfig(), SessionLink(ScriptedModes(modes)))
                record.save(cell.episodes)
                log.write(json.dumps(record.summary()) + "\n")
    return cfg


def snapshot(directory) -> dict[str, bytes]:
    return {name: GENERATED.sub("<time>", (directory / name).read_bytes().decode("latin-1")) for name in REPORT_FILES}


def test_the_report_command_rebuilds_the_report_eval_wrote(tmp_path, capsys):
    from agentic_exec.cli import main
    from experiments.eval_report import write_report

    cfg = fake_eval_run(tmp_path)
    summary = write_report(cfg)  # what eval ends with
    assert sorted(summary["files"]) == sorted(str(cfg.run_dir / f) for f in REPORT_FILES)
    original = snapshot(cfg.run_dir)
    for name in REPORT_FILES:
        (cfg.run_dir / name).unlink()
    config_before = (cfg.run_dir / "eval_config.json").read_text()

    assert main(["report", str(cfg.run_dir)]) == 0
    assert "report.html" in capsys.readouterr().out
    assert snapshot(cfg.run_dir) == original

    page = (cfg.run_dir / "report.html").read_text()
    for title in ("Table I", "Figure 6", "Figure 7", "Table III", "Table IV", "Figure 3", "Figure 5"):
        assert f">{title}" in page
    assert page.count("data:image/png;base64,") == 4  # Figures 6, 7, 3, 5, inlined: the page is one file
    table3 = json.loads((cfg.run_dir / "table3.json").read_text())
    rule = {r["mode"]: r for r in table3["pooled"]["threshold"]}
    assert rule["RETRY"]["decisions"] == rule["REPAIR"]["decisions"] == 3  # one each per episode
    assert sum(r["decisions"] for r in table3["pooled"]["always-execute"]) > 0  # EXECUTE decisions, replayed
    table4 = json.loads((cfg.run_dir / "table4.json").read_text())["pooled"]["threshold"]
    assert table4["successes"] == 2 and table4["recoveries_per_success"] == 2.0 and table4["steps_increase_mean"] > 0

    # Options change this report only; without training runs Figure 5 goes.
    from agentic_exec.cli import build_parser
    from experiments.report import write_analyses, write_html
    from experiments.report_cli import config_from_args

    args = build_parser().parse_args(["report", str(cfg.run_dir), "--delta-steps", "3", "--training-window", "2"])
    changed = config_from_args(args)
    assert (changed.delta_steps, changed.training_window, changed.training) == (3, 2, cfg.training)
    assert (cfg.run_dir / "eval_config.json").read_text() == config_before
    unlinked = cfg.model_copy(update={"training": [], "delta_steps": 3})
    write_analyses(unlinked)
    write_html(unlinked, "now", 0.0)
    assert json.loads((cfg.run_dir / "table3.json").read_text())["steps"] == 3
    assert not (cfg.run_dir / "figure5.png").exists()
    assert "No training runs given" in (cfg.run_dir / "report.html").read_text()


@pytest.mark.parametrize(
    ("make", "message"),
    [
        (lambda p: p / "nothing", "no such directory"),
        (lambda p: (p / "file").write_text("x") and p / "file", "is not a directory"),
        (lambda p: p, "is not an agentic-exec eval run directory (it has no eval_config.json)"),
        (lambda p: (p / "eval_config.json").write_text("{not json") and p, "eval_config.json: "),
        (lambda p: (p / "eval_config.json").write_text('{"episodes": 0}') and p, "episodes"),
    ],
)
def test_a_directory_that_is_no_eval_run_is_one_line_and_exit_status_2(tmp_path, capsys, make, message):
    from agentic_exec.cli import main

    assert main(["report", str(make(tmp_path))]) == 2
    err = capsys.readouterr().err
    assert message in err and len(err.strip().splitlines()) == 1 and "Traceback" not in err


def test_training_runs_that_are_not_there_are_refused(tmp_path, capsys):
    from agentic_exec.cli import main

    write_config(EvalConfig(suites=["libero_spatial"], tasks="0", run_dir=tmp_path))
    assert main(["report", str(tmp_path), "--training", f"x={tmp_path / 'gone'}"]) == 2
    err = capsys.readouterr().err
    assert "no checkpoints/metrics.jsonl" in err and len(err.strip().splitlines()) == 1
    with pytest.raises(SystemExit):  # not LABEL=RUN: argparse's usage error
        main(["report", str(tmp_path), "--training", "no-label"])

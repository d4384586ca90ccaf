"""Table I (experiments.table_one) on a small synthetic episode set with known answers: rates,
the paired difference and its interval, per-task rows, the averages beside the paper's, and the
Markdown / CSV forms; and the eval options (experiments.eval_cli, experiments.grid)."""

from __future__ import annotations

import csv
import io
import math

import pytest

from experiments import table_one


def _ep(suite: str, task: int, i: int, success: bool, reason: str = "") -> dict:
    return {
        "episode_id": f"{suite}/{task}/{i}/0",
        "suite": suite,
        "task_index": task,
        "success": success,
        "end_reason": reason or ("success" if success else "budget"),
        "steps": 100,
        "recoveries": {"RETRY": 0, "REPAIR": 0, "RESET": int(reason == "reset")},
    }


def _episodes() -> dict:
    """libero_spatial tasks 0 and 1, 5 paired episodes each. Always-execute: 4 successes (3 on
    task 0, 1 on task 1). Oracle: 7 (every one of always-execute's, plus 3 more; on task 1 one
    of its failures is a RESET). Under a second frozen policy the oracle gains 1 of 10."""
    base = [
        _ep("libero_spatial", t, i, s)
        for t, wins in ((0, 3), (1, 1))
        for i, s in enumerate([True] * wins + [False] * (5 - wins))
    ]
    oracle = [_ep("libero_spatial", 0, i, i < 5) for i in range(5)]
    oracle += [_ep("libero_spatial", 1, i, i < 2, reason="" if i < 4 else "reset") for i in range(5)]
    other_base = [_ep("libero_spatial", t, i, i == 0) for t in (0, 1) for i in range(5)]
    other = [_ep("libero_spatial", t, i, i == 0 or (t, i) == (0, 1)) for t in (0, 1) for i in range(5)]
    return {
        ("a", "standard", "always-execute"): base,
        ("a", "standard", "oracle"): oracle,
        ("b", "standard", "always-execute"): other_base,
        ("b", "standard", "oracle"): other,
    }


def _table() -> dict:
    return table_one.build(
        _episodes(),
        ["a", "b"],
        ["standard"],
        ["always-execute", "oracle"],
        {"libero_spatial": [0, 1]},
        5,
        "now",
    )


def _find(table, frozen, task, supervisor) -> dict:
    (row,) = [r for r in table["rows"] if (r["frozen"], r["task"], r["supervisor"]) == (frozen, task, supervisor)]
    return row


def test_the_paired_difference_and_its_interval_have_the_known_values():
    table = _table()
    base, oracle = _find(table, "a", "all", "always-execute"), _find(table, "a", "all", "oracle")
    assert (base["successes"], base["episodes"], oracle["successes"]) == (4, 10, 7)
    assert oracle["delta"] == pytest.approx(0.3) and "delta" not in base
    # Agresti-Min by hand: 3 pairs only the oracle won, 0 the other way; +0.5 each, n + 2 = 12.
    diff, half = (3.5 - 0.5) / 12, 1.959963984540054 * math.sqrt(4.0 - 3.0**2 / 12) / 12
    assert oracle["delta_ci"] == pytest.approx([diff - half, diff + half])
    assert oracle["delta_ci"] == pytest.approx([-0.0444, 0.5444], abs=1e-4)


def test_per_task_rows_and_a_reset_counting_as_a_failure():
    table = _table()
    t1 = _find(table, "a", 1, "oracle")
    assert (t1["successes"], t1["episodes"], t1["recoveries"]["RESET"]) == (2, 5, 1)
    assert t1["delta"] == pytest.approx(0.2)
    assert _find(table, "a", 0, "oracle")["delta"] == pytest.approx(0.4)


def test_the_average_per_suite_is_over_frozen_policies_beside_the_papers():
    (avg,) = _table()["averages"]
    assert avg["supervisor"] == "oracle" and avg["frozen_policies"] == 2
    assert avg["mean_delta"] == pytest.approx((0.3 + 0.1) / 2)
    assert avg["paper_delta"] == 5.1


def test_only_episodes_every_supervisor_finished_are_compared():
    episodes = _episodes()
    episodes[("a", "standard", "oracle")] = episodes[("a", "standard", "oracle")][:-1]  # one not finished
    table = table_one.build(
        episodes, ["a"], ["standard"], ["always-execute", "oracle"], {"libero_spatial": [0, 1]}, 5, ""
    )
    assert _find(table, "a", "all", "always-execute")["episodes"] == 9
    assert _find(table, "a", 1, "oracle")["episodes"] == 4


def test_markdown_and_csv_carry_the_same_rows():
    table = _table()
    text = table_one.markdown(table, "agentic-exec eval --episodes 5")
    assert "## a, standard" in text and "| libero_spatial | 40.0 (4/10) | 70.0 (7/10) | +30.0 pts [" in text
    assert "| standard | libero_spatial | oracle | 2 | +20.0 | +5.1 |" in text
    assert "| libero_spatial/1 | 20.0 (1/5) | 40.0 (2/5) | +20.0 pts [" in text
    rows = list(csv.DictReader(io.StringIO(table_one.to_csv(table["rows"]))))
    assert len(rows) == len(table["rows"]) == 2 * 3 * 2
    first = rows[1]
    assert (first["frozen"], first["task"], first["supervisor"], first["successes"]) == ("a", "all", "oracle", "7")
    assert float(first["delta"]) == pytest.approx(0.3) and rows[0]["delta"] == ""


def test_a_table_of_the_baseline_alone_has_one_column_per_cell():
    episodes = {k: v for k, v in _episodes().items() if k[2] == "always-execute"}
    table = table_one.build(episodes, ["a"], ["standard"], ["always-execute"], {"libero_spatial": [0, 1]}, 5, "now")
    lines = table_one.markdown(table).splitlines()
    at = lines.index("| suite | w/o (always-execute) |")
    assert lines[at + 1] == "|---|---|" and lines[at + 2] == "| libero_spatial | 40.0 (4/10) |"
    assert "| libero_spatial/0 | 60.0 (3/5) |" in lines


def test_a_supervisor_named_suite_keeps_its_column_in_the_per_task_rows():
    episodes = {(f, st, "suite" if s == "oracle" else s): v for (f, st, s), v in _episodes().items()}
    table = table_one.build(
        episodes, ["a"], ["standard"], ["always-execute", "suite"], {"libero_spatial": [0, 1]}, 5, "now"
    )
    lines = table_one.markdown(table).splitlines()
    assert "| suite | w/o (always-execute) | suite | Δ suite [95% CI] |" in lines
    assert "| task | w/o (always-execute) | suite | Δ suite [95% CI] |" in lines


def _eval(*argv: str):
    from agentic_exec.cli import build_parser
    from experiments.eval_cli import config_from_args

    return config_from_args(build_parser().parse_args(["eval", *argv]))


def test_eval_options_select_suites_tasks_and_supervisors(tmp_path):
    ckpt = tmp_path / "spatial.pt"
    ckpt.write_bytes(b"")
    cfg = _eval("--suites", "libero_spatial,libero_10", "--tasks", "0-2", "--supervisors", f"oracle,{ckpt}")
    assert cfg.selection() == {"libero_spatial": [0, 1, 2], "libero_10": [0, 1, 2]}
    assert cfg.supervisors == ["always-execute", "oracle", str(ckpt)]  # the w/o column is always there
    assert [f.spec() for f in cfg.frozen] == ["scripted-no-recovery=scripted,recover=false"]
    cfg = _eval("--tasks", "libero_goal:1,4,libero_object:0", "--supervisors", f"always-execute,mine={ckpt}")
    assert cfg.selection() == {"libero_goal": [1, 4], "libero_object": [0]}
    from experiments.grid import cell_dir, supervisor_name, supervisor_target

    assert [supervisor_name(s) for s in cfg.supervisors] == ["always-execute", "mine"]
    assert supervisor_target(cfg.supervisors[1]) == str(ckpt)
    assert (
        cell_dir(tmp_path, "f", "standard", cfg.supervisors[1], "libero_goal")
        == tmp_path / "f/standard/mine/libero_goal"
    )


def test_the_reports_command_line_gives_the_same_evaluation_back(tmp_path):
    import shlex

    from experiments.eval_report import command_line

    argv = ["--frozen", "dp=diffusion,checkpoint=policies/suite,threads=1", "--suites", "libero_object"]
    argv += ["--tasks", "0-2", "--episodes", "20", "--settings", "disturbance", "--supervisors", "oracle-push"]
    argv += ["--recovery", '{"gripper": "as-before"}', "--workers", "2", "--run-dir", str(tmp_path / "run")]
    cfg = _eval(*argv)
    line = command_line(cfg)
    assert '--recovery \'{"gripper": "as-before"}\'' in line
    assert _eval(*shlex.split(line)[2:]) == cfg


@pytest.mark.parametrize(
    ("argv", "says"),
    [
        (["--suites", "libero_90"], "unknown suite"),
        (["--tasks", "0-10"], "tasks are 0-9"),
        (["--settings", "windy"], "unknown setting"),
        (["--supervisors", "no/such.pt"], "unknown supervisors"),
        (["--frozen", "x=nosuchbackend"], "frozen policy x"),
        (["--frozen", "noequals"], "NAME=BACKEND"),
    ],
)
def test_a_bad_eval_option_is_a_usage_error_without_a_traceback(argv, says, capsys):
    from agentic_exec.cli import main

    try:
        status = main(["eval", *argv])
    except SystemExit as exc:  # argparse refuses a malformed option itself
        status = exc.code
    err = capsys.readouterr().err
    assert status == 2 and says in err.replace("\n", " ") and "Traceback" not in err


def test_a_policy_per_suite_has_rows_only_on_its_suite_and_leaves_the_others_paired():
    """One learned column with a checkpoint per suite: libero_spatial has one, libero_object not;
    libero_object's always-execute and oracle rows keep their pairs, its learned cells show '-'."""
    episodes = _episodes()
    learned = [_ep("libero_spatial", t, i, i < 4) for t in (0, 1) for i in range(5)]
    episodes[("a", "standard", "learned")] = learned
    for policy in ("always-execute", "oracle"):
        episodes[("a", "standard", policy)] += [
            _ep("libero_object", 0, i, i < 2 + (policy == "oracle")) for i in range(5)
        ]
    selection = {"libero_spatial": [0, 1], "libero_object": [0]}
    covered = {"always-execute": list(selection), "oracle": list(selection), "learned": ["libero_spatial"]}
    sups = ["always-execute", "oracle", "learned"]
    table = table_one.build(episodes, ["a"], ["standard"], sups, selection, 5, "now", covered)
    rows = {(r["suite"], r["task"], r["supervisor"]): r for r in table["rows"]}
    assert rows[("libero_spatial", "all", "learned")]["successes"] == 8
    assert rows[("libero_spatial", "all", "learned")]["delta"] == pytest.approx(0.4)
    assert ("libero_object", "all", "learned") not in rows
    assert rows[("libero_object", "all", "oracle")]["episodes"] == 5  # not emptied by the missing column
    assert rows[("libero_object", "all", "oracle")]["delta"] == pytest.approx(0.2)
    assert {(a["suite"], a["supervisor"]) for a in table["averages"]} == {
        ("libero_spatial", "oracle"),
        ("libero_spatial", "learned"),
        ("libero_object", "oracle"),
    }
    text = table_one.markdown(table)
    assert "| libero_object | 40.0 (2/5) | 60.0 (3/5) | +20.0 pts [" in text and text.count("| - | - |") == 2


def test_a_checkpoint_path_with_the_suite_field_gives_cells_where_its_file_is(tmp_path):
    from experiments.grid import cells, covered, supervisor_target

    (tmp_path / "suite-libero_spatial.safetensors").write_bytes(b"")
    spec = f"learned={tmp_path}/suite-{{suite}}.safetensors"
    cfg = _eval("--suites", "libero_spatial,libero_object", "--tasks", "0", "--supervisors", spec)
    assert supervisor_target(spec, "libero_spatial") == str(tmp_path / "suite-libero_spatial.safetensors")
    assert [(c[2], c[3]) for c in cells(cfg) if c[1] == "standard"] == [
        ("always-execute", "libero_spatial"),
        ("always-execute", "libero_object"),
        (spec, "libero_spatial"),
    ]
    assert covered(cfg)["learned"] == ["libero_spatial"]
    with pytest.raises(ValueError, match="needs the file of at least one suite"):
        _eval("--suites", "libero_object", "--supervisors", spec)

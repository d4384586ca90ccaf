"""`eval --adopt`: a train run's paired evaluation becomes the grid's cells, on constructed run
directories (the real train run's is adopted in tests/integration/test_train.py)."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from experiments.adopt import adopt
from experiments.grid import EvalConfig, FrozenPolicy, cell_dir, cell_episodes, cell_rollout, planned_ids
from sim_worker.rollout import RUN_IDENTITY


def grid(tmp_path: Path, checkpoint: Path, **changes) -> EvalConfig:
    values = dict(
        frozen=[FrozenPolicy.parse("nr=scripted,recover=false")],
        suites=["libero_spatial"],
        tasks="0,1",
        episodes=2,
        settings=["disturbance"],
        supervisors=["always-execute", f"suite={checkpoint}"],
        references_dir=tmp_path / "references",
        adopt=[tmp_path / "train"],
        run_dir=tmp_path / "table1",
    )
    return EvalConfig(**{**values, **changes})


def train_run(tmp_path: Path, weights: bytes = b"weights", **settings) -> Path:
    """A finished train run's files as `agentic-exec train` leaves them: its checkpoint and its
    evaluation of the learned policy and always-execute, with the rollout settings train uses."""
    run = tmp_path / "train"
    run.mkdir()
    (run / "policy.safetensors").write_bytes(weights)
    (tmp_path / "references").mkdir(exist_ok=True)
    cfg = grid(tmp_path, run / "policy.safetensors", adopt=[])
    ids = planned_ids(cfg, "libero_spatial")
    for policy, target in (("learned", "runs/x/policy.safetensors"), ("always-execute", "always-execute")):
        out = run / "eval" / "disturbance" / policy
        out.mkdir(parents=True)
        rollout = cell_rollout(cfg, (cfg.frozen[0], "disturbance", target, "libero_spatial")).to_dict()
        (out / "config.json").write_text(json.dumps({**rollout, "workers": 2, "save_facts": False, **settings}))
        rows = [{"episode_id": e, "success": i % 2 == 0, "policy": policy} for i, e in enumerate(ids)]
        (out / "episodes.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
    return run


def test_the_learned_policy_and_the_baseline_become_the_cells_of_their_supervisors(tmp_path):
    run = train_run(tmp_path)
    elsewhere = tmp_path / "policies" / "suite.safetensors"  # the same checkpoint, copied
    elsewhere.parent.mkdir()
    elsewhere.write_bytes(b"weights")
    cfg = grid(tmp_path, elsewhere)
    lines = adopt(cfg)
    assert len(lines) == 2 and all("4 episodes adopted" in line for line in lines)
    for supervisor, policy in ((f"suite={elsewhere}", "learned"), ("always-execute", "always-execute")):
        cell = (cfg.frozen[0], "disturbance", supervisor, "libero_spatial")
        rows = cell_episodes(cfg, cell)
        assert [r["episode_id"] for r in rows] == planned_ids(cfg, "libero_spatial")
        assert {r["policy"] for r in rows} == {policy}
        moved = json.loads(
            (cell_dir(cfg.run_dir, "nr", "disturbance", supervisor, "libero_spatial") / "config.json").read_text()
        )
        now = cell_rollout(cfg, cell).to_dict()
        assert {k: moved[k] for k in RUN_IDENTITY} == {k: now[k] for k in RUN_IDENTITY}  # it resumes as the grid's
        assert moved["save_facts"] is False and moved["adopted_from"] == str(run / "eval" / "disturbance" / policy)
    assert adopt(cfg) == []  # a second time: the cells are the grid's own now, nothing is copied again


def test_another_checkpoint_or_other_settings_are_not_adopted_and_say_why(tmp_path):
    train_run(tmp_path, weights=b"other weights")
    other = tmp_path / "other.safetensors"
    other.write_bytes(b"weights")
    lines = adopt(grid(tmp_path, other))  # the baseline still fits, the learned policy does not
    assert lines[0].endswith("4 episodes adopted as always-execute / disturbance")
    assert "not adopted" in lines[1] and "learned: no supervisor of this grid is its checkpoint" in lines[1]


@pytest.mark.parametrize(
    ("settings", "named"), [({"seed": 1}, "seed"), ({"backend_options": {"recover": True}}, "no frozen policy")]
)
def test_a_run_that_fits_no_cell_is_refused_with_the_reason(tmp_path, settings, named):
    run = train_run(tmp_path, **settings)
    with pytest.raises(ValueError, match=named):
        adopt(grid(tmp_path, run / "policy.safetensors"))
    assert not (tmp_path / "table1").exists() or not list((tmp_path / "table1").rglob("episodes.jsonl"))


def test_other_reference_libraries_are_other_settings(tmp_path):
    run = train_run(tmp_path, references_dir=str(tmp_path / "elsewhere"))
    with pytest.raises(ValueError, match="references_dir"):
        adopt(grid(tmp_path, run / "policy.safetensors"))


def test_a_directory_that_is_no_finished_train_run_is_a_config_problem(tmp_path):
    (tmp_path / "train").mkdir()
    (tmp_path / "ckpt.safetensors").write_bytes(b"w")
    with pytest.raises(ValueError, match="not a finished train run .* and not an eval run directory"):
        grid(tmp_path, tmp_path / "ckpt.safetensors")
    with pytest.raises(ValueError, match="this grid's own run directory"):
        grid(tmp_path, tmp_path / "ckpt.safetensors", adopt=[tmp_path / "table1"])


def test_the_command_table_one_prints_gives_back_the_config(tmp_path):
    """table1.md names the command that resumes the run: a shell reads it back, a training label
    with a space and the adopted runs included."""
    import shlex

    from agentic_exec.cli import build_parser
    from experiments.eval_cli import config_from_args
    from experiments.eval_report import command_line

    run = train_run(tmp_path)
    seeds = tmp_path / "seed0" / "checkpoints"
    seeds.mkdir(parents=True)
    (seeds / "metrics.jsonl").write_text("{}\n")
    cfg = grid(tmp_path, run / "policy.safetensors", training=[f"DAgger D6={seeds.parent}"])
    words = shlex.split(command_line(cfg))
    assert words[:2] == ["agentic-exec", "eval"]
    again = config_from_args(build_parser().parse_args(words[1:]))
    assert again.model_dump() == cfg.model_dump()


def test_a_checkpoint_per_suite_takes_the_runs_learned_cell_of_its_suite(tmp_path):
    train_run(tmp_path)
    policies = tmp_path / "policies"
    policies.mkdir()
    (policies / "libero_spatial.safetensors").write_bytes(b"weights")
    cfg = grid(tmp_path, policies / "{suite}.safetensors", suites=["libero_spatial", "libero_object"], tasks="0,1")
    assert sorted(line.rsplit(" as ", 1)[1] for line in adopt(cfg)) == [
        "always-execute / disturbance",
        "suite / disturbance",
    ]
    moved = json.loads(
        (cell_dir(cfg.run_dir, "nr", "disturbance", "suite", "libero_spatial") / "config.json").read_text()
    )
    assert moved["supervisor"] == str(policies / "libero_spatial.safetensors")


def test_another_eval_run_directorys_cells_join_the_grid(tmp_path):
    """A grid run in parts: the cells of one suite's eval run directory join the table of the
    others, each into the cell of its supervisor (a checkpoint matched by its bytes), with the
    grid's own frozen policy name; a cell of a supervisor the table does not have stays out, with the reason."""
    from experiments.grid import write_config

    checkpoint = tmp_path / "policies" / "suite.safetensors"
    checkpoint.parent.mkdir()
    checkpoint.write_bytes(b"weights")
    (tmp_path / "references").mkdir()
    part = grid(
        tmp_path,
        checkpoint,
        adopt=[],
        run_dir=tmp_path / "part",
        frozen=[FrozenPolicy.parse("other=scripted,recover=false")],
    )
    write_config(part)
    ids = planned_ids(part, "libero_spatial")
    for supervisor in part.supervisors:
        cell = (part.frozen[0], "disturbance", supervisor, "libero_spatial")
        out = cell_dir(part.run_dir, "other", "disturbance", supervisor, "libero_spatial")
        out.mkdir(parents=True)
        (out / "config.json").write_text(json.dumps(cell_rollout(part, cell).to_dict()))
        rows = [{"episode_id": e, "success": True, "policy": supervisor} for e in ids]
        (out / "episodes.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
    stray = cell_dir(part.run_dir, "other", "disturbance", "threshold", "libero_spatial")  # not in the table
    stray.mkdir(parents=True)
    rollout = cell_rollout(part, (part.frozen[0], "disturbance", "threshold", "libero_spatial")).to_dict()
    (stray / "config.json").write_text(json.dumps(rollout))
    (stray / "episodes.jsonl").write_text(json.dumps({"episode_id": ids[0], "success": False}) + "\n")

    copied = tmp_path / "elsewhere.safetensors"  # the table names the same checkpoint by another path
    copied.write_bytes(b"weights")
    cfg = grid(tmp_path, copied, adopt=[part.run_dir])
    lines = adopt(cfg)
    assert sorted(line.rsplit(" as ", 1)[1] for line in lines if "adopted as" in line) == [
        "always-execute / disturbance",
        "suite / disturbance",
    ]
    assert any(
        line.startswith("not adopted: ") and "no supervisor of this grid is 'threshold'" in line for line in lines
    )
    for supervisor in cfg.supervisors:
        rows = cell_episodes(cfg, (cfg.frozen[0], "disturbance", supervisor, "libero_spatial"))
        assert [r["episode_id"] for r in rows] == ids and {r["policy"] for r in rows} != {None}
    moved = json.loads(
        (cell_dir(cfg.run_dir, "nr", "disturbance", "suite", "libero_spatial") / "config.json").read_text()
    )
    assert moved["supervisor"] == str(copied) and moved["adopted_from"].endswith(
        "other/disturbance/suite/libero_spatial"
    )
    assert [line for line in adopt(cfg) if "adopted as" in line] == []  # the grid's own now

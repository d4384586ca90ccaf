"""`agentic-exec train` end to end on real LIBERO episodes: the oracle's warm start and a DAgger
round; one policy for two tasks (references collected, PPO in a trainer process, the paired
evaluation per task and pooled, its table and plots); and joining a running trainer whose critic
does not fit is refused clearly."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest

from experiments.train import TrainConfig, run_train
from services.supervisor.settings import SupervisorSettings
from sim_worker.teacher import teacher_episodes
from trainer.server import start_trainer
from trainer.settings import TrainerSettings

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def references(tmp_path_factory):
    """One reference directory for the module: a library the first run collects serves the later
    runs of the same task (the library is per low-level policy, suite and task)."""
    return tmp_path_factory.mktemp("references")


def test_joining_a_trainer_with_another_critic_size_is_refused(tmp_path):
    trainer = start_trainer(TrainerSettings(port=0, checkpoint_dir=tmp_path / "ckpt", privileged_dim=3, hidden=(8, 8)))
    try:
        cfg = TrainConfig(
            decisions=10,
            workers=0,
            trainer=trainer.address,
            references=tmp_path / "refs",
            reference_successes=2,
            backend_options={"noise": 0.0},
            run_dir=tmp_path / "run",
        )
        with pytest.raises(ValueError, match="critic input of 3"):
            run_train(cfg, progress=False)
    finally:
        trainer.stop(0)


def warm_start_config(references, run_dir, **changes) -> TrainConfig:
    """The expert without self-recovery, an oracle warm start of two rounds, then PPO."""
    values = dict(
        decisions=120,
        batch_decisions=20,
        max_steps=150,
        eval_episodes=1,
        eval_settings=["disturbance"],
        reference_successes=2,
        workers=0,
        hidden=(16, 16),
        backend_options={"recover": False},
        train_setting="disturbance",
        warm_start="oracle",
        warm_start_episodes=2,
        warm_start_rounds=2,
        round_eval_episodes=1,
        imitation={"epochs": 20},
        baselines=["always-execute"],
        timeout="failure",
        references=references,
        run_dir=run_dir,
    )
    return TrainConfig(**{**values, **changes})


@pytest.fixture(scope="module")
def warm_run(references, tmp_path_factory):
    """(summary, run directory) of one run of `warm_start_config`, uninterrupted."""
    run_dir = tmp_path_factory.mktemp("warm") / "run"
    return run_train(warm_start_config(references, run_dir), progress=False), run_dir


def test_warm_start_imitates_the_oracle_and_the_trainer_goes_on_from_it(warm_run, references):
    """The oracle supervises the teacher episodes of the expert without self-recovery, their
    decisions are replayed into the actor's own observations (the replay checks its q scores
    against the live session's); a DAgger round lets the student supervise and the oracle label
    its decisions from the saved simulator facts; the last student becomes the trainer's first
    checkpoint, and PPO goes on from it (generation 2) within the same decision budget."""
    summary, run_dir = warm_run
    warm = summary["warm_start"]
    assert warm["teacher_episodes"] == 2 and warm["episodes"] == 4
    assert warm["decisions"] == sum(warm["teacher_modes"].values()) == sum(r["decisions"] for r in warm["rounds"])
    assert [r["supervisor"] for r in warm["rounds"]] == ["oracle", "student"]
    assert warm["rounds"][0]["agreement"] == 1.0  # the teacher's labels are what it carried out
    assert warm["decisions"] > 2 and 0.0 <= warm["metrics"]["imitation/accuracy"] <= 1.0
    assert warm["decisions"] < 120 <= summary["decisions"]  # the teacher's decisions are part of the budget
    teacher = (run_dir / "warm_start" / "episodes.jsonl").read_text().splitlines()
    assert len(teacher) == 2
    student_run = run_dir / "warm_start" / "round01"
    assert len((student_run / "episodes.jsonl").read_text().splitlines()) == 2
    assert (run_dir / "warm_start" / "student_round00.safetensors").is_file()
    # The oracle's labels rebuilt from the saved facts are the decisions it took live.
    session = SupervisorSettings(references_dir=references, rest_port=None).session_config()
    live = teacher_episodes(run_dir / "warm_start", "scripted", references, session, "live")
    relabelled = teacher_episodes(run_dir / "warm_start", "scripted", references, session, "oracle")
    assert [e.modes.tolist() for e in live] == [e.modes.tolist() for e in relabelled]
    pending = teacher_episodes(run_dir / "warm_start", "scripted", references, session, "oracle-pending", 10)
    assert [e.modes.tolist() for e in live] == [e.modes.tolist() for e in pending]  # following its own labels
    metrics = [json.loads(line) for line in (run_dir / "checkpoints" / "metrics.jsonl").read_text().splitlines()]
    (dagger,) = [m for m in metrics if m.get("phase") == "dagger"]  # the round the student supervised,
    assert dagger["decisions"] == warm["rounds"][0]["decisions"]  # at the decisions it was fitted on
    # each round's student evaluated greedily on the evaluation's first episode
    evaluated = [m for m in metrics if m.get("phase") == "dagger-eval"]
    assert [m["round"] for m in evaluated] == [0, 1] and [m["eval/episodes"] for m in evaluated] == [1, 1]
    assert [m["decisions"] for m in evaluated] == [warm["rounds"][0]["decisions"], warm["decisions"]]
    assert [m["eval/success_rate"] for m in evaluated] == [r["evaluated"]["successes"] for r in warm["rounds"]]
    assert dagger["charts/success_rate"] == warm["rounds"][1]["successes"] / 2
    assert metrics[-1]["generation"] == 2  # resumed from the warm start's checkpoint
    assert {(r["setting"], r["policy"]) for r in summary["rows"]} == {
        ("disturbance", "learned"),
        ("disturbance", "always-execute"),
    }


def test_an_interrupted_run_resumes_without_doing_finished_work_again(warm_run, tmp_path, references):
    """A run cut off in its second DAgger round, run again: the teacher's episodes and the first
    student episode are kept (their logged rows, wall times included, are unchanged), only the
    missing episode runs, and the warm start's outcome is the one an uninterrupted run had. Run
    again once finished, it simulates nothing. Other settings are refused, naming them."""
    first, whole = warm_run
    run = tmp_path / "run"
    # the run as a kill in its second DAgger round leaves it, here in another directory
    shutil.copytree(whole / "warm_start", run / "warm_start")
    shutil.copy(whole / "config.json", run / "config.json")
    for config in run.rglob("config.json"):  # the students' paths name the run's directory
        config.write_text(config.read_text().replace(str(whole), str(run)))
    for name in ("warm_start.json", "student_round01.safetensors"):
        (run / "warm_start" / name).unlink(missing_ok=True)
    shutil.rmtree(run / "warm_start" / "eval_round01", ignore_errors=True)
    student_log = run / "warm_start" / "round01" / "episodes.jsonl"
    kept = student_log.read_text().splitlines()[0]
    student_log.write_text(kept + '\n{"episode_id": "torn')  # a kill while the second row was written
    (run / "warm_start" / "round01" / "summary.json").unlink()
    teacher_before = (run / "warm_start" / "episodes.jsonl").read_text()
    # the metrics the cut-off run had written: its first student's evaluation
    (run / "checkpoints").mkdir()
    written = (whole / "checkpoints" / "metrics.jsonl").read_text().splitlines()
    (run / "checkpoints" / "metrics.jsonl").write_text(
        "".join(line + "\n" for line in written if json.loads(line).get("round") == 0)
    )

    resumed = run_train(warm_start_config(references, run, workers=1), progress=False)  # workers may change
    assert resumed["resumed"] and not first["resumed"]
    assert (run / "warm_start" / "episodes.jsonl").read_text() == teacher_before
    rows = student_log.read_text().splitlines()
    assert rows[0] == kept and len(rows) == 2
    assert rows == (whole / "warm_start" / "round01" / "episodes.jsonl").read_text().splitlines()[:1] + rows[1:]
    for key in ("decisions", "episodes", "teacher_modes"):
        assert resumed["warm_start"][key] == first["warm_start"][key], key
    outcomes = [(r["successes"], r["labels"]) for r in first["warm_start"]["rounds"]]
    assert [(r["successes"], r["labels"]) for r in resumed["warm_start"]["rounds"]] == outcomes
    metrics = [json.loads(line) for line in (run / "checkpoints" / "metrics.jsonl").read_text().splitlines()]
    assert [m["round"] for m in metrics if m.get("phase") == "dagger-eval"] == [0, 1]  # not twice

    evaluated = (run / "eval" / "disturbance" / "learned" / "episodes.jsonl").read_text()
    again = run_train(warm_start_config(references, run), progress=False)
    assert again["decisions"] == resumed["decisions"] and again["rows"] == resumed["rows"]
    assert (run / "eval" / "disturbance" / "learned" / "episodes.jsonl").read_text() == evaluated
    assert (run / "warm_start" / "episodes.jsonl").read_text() == teacher_before

    with pytest.raises(ValueError, match=r"other settings \(decisions: 120 then, 200 now\).*another --run-dir"):
        run_train(warm_start_config(references, run, decisions=200), progress=False)


def test_eval_adopts_the_train_runs_evaluation_as_its_table_one_cells(warm_run, tmp_path, references):
    """`eval --adopt`: the train run's paired evaluation (the learned policy and always-execute)
    is the grid's learned and always-execute cells, episode for episode, with the simulator facts
    train saved, so Table I and the degradation labels cover them without simulating again."""
    from experiments.eval_report import run_eval
    from experiments.grid import EvalConfig, FrozenPolicy
    from sim_worker.run_dir import RunDir

    summary, run = warm_run
    cfg = EvalConfig(
        frozen=[FrozenPolicy.parse("nr=scripted,recover=false")],
        suites=["libero_spatial"],
        tasks="0",
        episodes=1,
        settings=["disturbance"],
        supervisors=["always-execute", f"learned={run / 'policy.safetensors'}"],
        max_steps=150,
        references_dir=references,
        adopt=[run],
        workers=0,
        run_dir=tmp_path / "table1",
    )
    done = run_eval(cfg, progress=False, until=lambda: pytest.fail("an adopted episode was simulated again"))
    assert done["complete"] and len(done["adopted"]) == 2
    for policy in ("learned", "always-execute"):
        adopted = cfg.run_dir / "nr" / "disturbance" / policy / "libero_spatial" / "episodes.jsonl"
        assert adopted.read_text() == (run / "eval" / "disturbance" / policy / "episodes.jsonl").read_text()
    trained = {r["policy"]: r["successes"] for r in summary["rows"]}
    table = {r["supervisor"]: r["successes"] for r in done["table"]["rows"] if r["task"] == "all"}
    assert table == trained
    logs = cfg.run_dir.rglob("episodes.jsonl")
    decisions = sum(len(json.loads(line)["decisions"]) for log in logs for line in log.read_text().splitlines())
    assert done["labels"] == decisions
    labels = [json.loads(line) for line in (cfg.run_dir / "labels.jsonl").read_text().splitlines()]
    assert all(lab["degradation"] != "unlabelled" for lab in labels)
    learned = RunDir(cfg.run_dir / "nr" / "disturbance" / "learned" / "libero_spatial")
    for row in learned.read_episodes():
        with np.load(learned.episode_file(row)) as z:
            assert z["oracle_facts"].shape[0] > 0


def test_one_policy_for_two_tasks_with_a_warm_start_evaluated_per_task_and_pooled(tmp_path, references):
    """Two libero_spatial tasks, one learner: a reference library collected per task, the oracle's
    teacher episodes spread over both, training episodes dealt in turn, the same fixed-size critic
    vector on both tasks, PPO updates published by the trainer process, the paired evaluation of
    the policy it published last, per task and pooled, with the run directory's files."""
    import numpy as np

    from sim_worker.critic import CRITIC_DIM
    from sim_worker.run_dir import RunDir

    cfg = TrainConfig(
        tasks="0-1",
        task_block=1,
        decisions=55,
        batch_decisions=15,
        max_steps=150,
        eval_episodes=1,
        eval_settings=["disturbance"],
        baselines=["always-execute"],
        reference_successes=2,
        workers=0,
        hidden=(16, 16),
        backend_options={"noise": 0.0},
        train_setting="disturbance",
        warm_start="oracle",
        warm_start_episodes=2,
        imitation={"epochs": 5},
        references=references,
        run_dir=tmp_path / "run",
    )
    summary = run_train(cfg, progress=False)
    run = tmp_path / "run"
    for task in (0, 1):
        assert (references / f"scripted__libero_spatial__task{task:02d}.npz").is_file()
    assert summary["tasks"] == summary["eval_tasks"] == [0, 1] and summary["task"] is None
    teacher = [json.loads(line) for line in (run / "warm_start" / "episodes.jsonl").read_text().splitlines()]
    assert sorted(r["task_index"] for r in teacher) == [0, 1]  # ceil(2 / 2) per task
    for row in teacher:  # the critic's vector has one size on every task
        with np.load(RunDir(run / "warm_start").episode_file(row)) as z:
            assert z["critic"].shape[1] == CRITIC_DIM
    trained = [json.loads(line) for line in (run / "training" / "round00" / "episodes.jsonl").read_text().splitlines()]
    assert [r["task_index"] for r in trained][:2] == [0, 1]  # dealt in turn
    assert summary["warm_start"]["decisions"] < 55 <= summary["decisions"] and summary["policy_version"] >= 1
    rows = {(r["task"], r["policy"]): r for r in summary["rows"]}
    assert set(rows) == {(t, p) for t in (0, 1, "all") for p in ("learned", "always-execute")}
    assert rows[("all", "learned")]["episodes"] == 2 and "delta_ci" in rows[("all", "learned")]
    assert "delta" in rows[(0, "learned")] and "delta" not in rows[(0, "always-execute")]
    assert all(r["episodes"] == 1 for (task, _), r in rows.items() if task != "all")  # the same episode for each
    assert json.loads((run / "config.json").read_text())["tasks"] == "0-1"
    assert summary["dropped"]["generation"] == 0
    for name in ("success.png", "training_curve.png", "policy.safetensors", "summary.json", "trainer.log"):
        assert (run / name).is_file(), name
    metrics = (run / "checkpoints" / "metrics.jsonl").read_text().splitlines()
    assert "losses/policy_loss" in json.loads(metrics[-1]) and json.loads(metrics[-1])["generation"] == 2
    assert any((run / "tensorboard").iterdir())
    assert json.loads((run / "summary.json").read_text())["checkpoint"].endswith("policy.safetensors")


def test_a_task_whose_policy_never_fills_a_library_trains_without_one_and_says_so(tmp_path):
    """20 steps are too few for the expert to succeed: the collection gives up after its 8
    episodes, and the run goes on with q_global held at 1 on that task instead of stopping
    (it used to raise after the collection), naming the task and why in its summary."""
    cfg = TrainConfig(
        decisions=8,
        batch_decisions=8,
        max_steps=20,
        eval_episodes=1,
        eval_settings=["standard"],
        baselines=["always-execute"],
        reference_successes=2,
        workers=0,
        hidden=(8, 8),
        backend_options={"noise": 0.0},
        references=tmp_path / "refs",
        run_dir=tmp_path / "run",
    )
    summary = run_train(cfg, progress=False)
    assert summary["without_library"] == {"0": "0 of 8 reference episodes succeeded, 2 needed"}
    assert not any((tmp_path / "refs").glob("*.npz"))
    assert summary["decisions"] >= 8 and {r["policy"] for r in summary["rows"]} == {"learned", "always-execute"}
    tried = sum(
        len(p.read_text().splitlines()) for p in (tmp_path / "run" / "references").glob("round*/episodes.jsonl")
    )
    assert tried == 8
    # A second run on the same libraries does not try the task again: the collection's record says why.
    again = run_train(cfg.replace(run_dir=tmp_path / "run2"), progress=False)
    assert not (tmp_path / "run2" / "references").exists()
    why = again["without_library"]["0"]
    assert why.startswith("0 of 8 reference episodes succeeded in an earlier collection, 2 needed; delete ")
    assert why.endswith("scripted__libero_spatial__task00.unfilled.json to collect again")

import numpy as np
import pytest

from agentic_exec.suites import TaskSelectionError, parse_task_id, parse_task_range
from sim_worker.action_queue import ActionQueue
from sim_worker.episode import episode_seed
from sim_worker.rollout import RolloutConfig, plan_jobs


def test_task_range_forms():
    assert parse_task_range("0-9") == list(range(10))
    assert parse_task_range("3") == [3]
    assert parse_task_range("0,2-4,2") == [0, 2, 3, 4]
    assert parse_task_range("all") == list(range(10))


@pytest.mark.parametrize("text", ["", "a", "5-2", "0-10", "1,,2", "-3"])
def test_bad_task_ranges_name_the_valid_ones(text):
    with pytest.raises(TaskSelectionError, match="0-9|e.g."):
        parse_task_range(text)


def test_task_id_round_trip_and_errors():
    assert parse_task_id("libero_object/7") == ("libero_object", 7)
    with pytest.raises(TaskSelectionError, match="libero_spatial"):
        parse_task_id("libero_nope/1")
    with pytest.raises(TaskSelectionError, match="<suite>/<index>"):
        parse_task_id("libero_spatial")


def test_jobs_group_episodes_by_task_and_cover_every_episode(tmp_path):
    cfg = RolloutConfig(tasks=[0, 1, 2], episodes=4, workers=2, run_dir=tmp_path)
    jobs = plan_jobs(cfg)
    assert len(jobs) == 3 and all(len({s.task_index for s in job}) == 1 for job in jobs)
    assert sorted((s.task_index, s.init_state) for job in jobs for s in job) == [
        (t, e) for t in range(3) for e in range(4)
    ]


def test_a_single_task_is_split_across_workers(tmp_path):
    jobs = plan_jobs(RolloutConfig(tasks=[5], episodes=6, workers=3, run_dir=tmp_path))
    assert [len(j) for j in jobs] == [2, 2, 2]


def test_episode_seeds_are_stable_and_distinct():
    seeds = {episode_seed(0, "libero_spatial", t, e) for t in range(10) for e in range(50)}
    assert len(seeds) == 500
    assert episode_seed(0, "libero_spatial", 1, 2) == episode_seed(0, "libero_spatial", 1, 2)
    assert episode_seed(1, "libero_spatial", 1, 2) != episode_seed(0, "libero_spatial", 1, 2)


def test_bad_rollout_config_is_refused(tmp_path):
    with pytest.raises(ValueError, match="episodes"):
        RolloutConfig(episodes=0, run_dir=tmp_path)
    with pytest.raises(TaskSelectionError):
        RolloutConfig(suite="libero_nope", run_dir=tmp_path)


class _ChunkSource:
    def __init__(self, chunk: int):
        self.chunk, self.calls = chunk, 0

    def infer(self, obs):
        self.calls += 1
        return np.arange(self.chunk * 7, dtype=np.float32).reshape(self.chunk, 7) + 100 * self.calls


def test_action_queue_hands_out_chunk_rows_in_order_and_drops():
    source = _ChunkSource(chunk=3)
    queue = ActionQueue(source)
    rows = [queue.next(None) for _ in range(4)]
    assert source.calls == 2
    assert [r[0] for r in rows] == [100, 107, 114, 200]
    assert queue.drop() == 2 and len(queue) == 0
    assert queue.next(None)[0] == 300 and source.calls == 3


def test_action_queue_refuses_a_malformed_chunk():
    class Flat:
        def infer(self, obs):
            return np.zeros(7)

    with pytest.raises(ValueError, match="chunk, action_dim"):
        ActionQueue(Flat()).next(None)


def test_resume_keeps_finished_episodes_and_plans_only_the_missing_ones(tmp_path):
    import json

    from sim_worker.rollout import RolloutError, resume
    from sim_worker.run_dir import RunDir

    cfg = RolloutConfig(tasks=[0, 1], episodes=3, workers=1, backend="constant", run_dir=tmp_path)
    jobs = plan_jobs(cfg)
    first, second = jobs[0][0], jobs[1][2]
    rows = [
        {"episode_id": first.episode_id, "task_index": 0, "seed": first.seed},
        {"episode_id": "other/run/0/1", "task_index": 5, "seed": 1},
        {"episode_id": second.episode_id, "task_index": 1, "seed": second.seed},
        {"episode_id": first.episode_id, "task_index": 0, "seed": first.seed},  # reported twice: counted once
    ]
    (tmp_path / "episodes.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows) + '{"episode_id": "tor')
    (tmp_path / "config.json").write_text(json.dumps(cfg.to_dict()))
    done, left = resume(cfg, RunDir(tmp_path), jobs)
    assert [r["episode_id"] for r in done] == [first.episode_id, second.episode_id]
    remaining = [s.episode_id for job in left for s in job]
    assert len(remaining) == 4 and first.episode_id not in remaining and second.episode_id not in remaining
    assert {s.seed for job in left for s in job} == {s.seed for job in jobs for s in job} - {first.seed, second.seed}
    log = (tmp_path / "episodes.jsonl").read_text()
    assert log.endswith("\n") and "tor" not in log and "other/run/0/1" in log  # torn line dropped, others kept

    (tmp_path / "config.json").write_text(json.dumps({**cfg.to_dict(), "seed": 3}))
    with pytest.raises(RolloutError, match=r"other settings \(seed\)"):
        resume(cfg, RunDir(tmp_path), jobs)


def test_a_fresh_run_directory_runs_everything(tmp_path):
    from sim_worker.rollout import resume
    from sim_worker.run_dir import RunDir

    cfg = RolloutConfig(tasks=[0], episodes=2, workers=1, backend="constant", run_dir=tmp_path)
    assert resume(cfg, RunDir(tmp_path), plan_jobs(cfg)) == ([], plan_jobs(cfg))


def test_training_across_tasks_deals_blocks_of_episodes_round_robin(tmp_path):
    cfg = RolloutConfig(tasks=[0, 3, 7], episodes=5, round_robin=2, workers=2, seed=4, run_dir=tmp_path)
    jobs = plan_jobs(cfg)
    assert [(job[0].task_index, [s.init_state for s in job]) for job in jobs] == [
        (0, [0, 1]), (3, [0, 1]), (7, [0, 1]),
        (0, [2, 3]), (3, [2, 3]), (7, [2, 3]),
        (0, [4]), (3, [4]), (7, [4]),
    ]  # fmt: skip
    # The same episodes as the grouped plan (seeds from the run seed), only dealt in turn.
    grouped = plan_jobs(cfg.replace(round_robin=0))
    assert sorted(s.episode_id for job in jobs for s in job) == sorted(s.episode_id for job in grouped for s in job)
    assert {s.seed for job in jobs for s in job} == {s.seed for job in grouped for s in job}
    assert plan_jobs(cfg) == jobs  # reproducible
    # A run stopped after any number of jobs has drawn every task alike (to within one block).
    for stop in range(1, len(jobs) + 1):
        counts = [sum(len(j) for j in jobs[:stop] if j[0].task_index == t) for t in (0, 3, 7)]
        assert max(counts) - min(counts) <= 2
    later = plan_jobs(cfg.replace(first_episode=5, episodes=2))
    assert [(j[0].task_index, [s.init_state for s in j]) for j in later] == [(0, [5, 6]), (3, [5, 6]), (7, [5, 6])]

"""A run's episodes in the order it planned them, whatever order its workers finished them in."""

from __future__ import annotations

import json

from sim_worker.episode import EpisodeSpec, episode_seed
from sim_worker.rollout import RolloutConfig, in_plan_order, plan_jobs


def test_rows_come_back_in_plan_order_and_unknown_ones_last(tmp_path):
    cfg = RolloutConfig(tasks=[0, 3], episodes=4, first_episode=48, seed=5, workers=2, run_dir=tmp_path)
    (tmp_path / "config.json").write_text(json.dumps(cfg.to_dict()))
    planned = [spec.episode_id for job in plan_jobs(cfg) for spec in job]
    assert len(planned) == 8
    finished = [{"episode_id": e} for e in planned[::-1]] + [{"episode_id": "other/0/0/1"}]
    assert [r["episode_id"] for r in in_plan_order(tmp_path, finished)] == [*planned, "other/0/0/1"]
    # the plan's first episode: task 0, episode 48 -> initial state 48
    first = EpisodeSpec("libero_spatial", 0, 48, episode_seed(5, "libero_spatial", 0, 48)).episode_id
    assert planned[0] == first

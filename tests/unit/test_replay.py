"""A stored episode replayed through a supervision session (sim_worker/replay.py,
experiments/quality_replay.py) sees what the live supervisor saw: the same q_local and q_global
at every nominal step and every decision, EXECUTE ones included, across rollbacks; a decision
row whose scores differ is refused."""

from __future__ import annotations

import json

import numpy as np
import pytest

from agentic_exec.contract import ExecutionMode
from agentic_exec.method.policies import AlwaysExecutePolicy, PolicyHolder
from agentic_exec.method.session import EpisodeInfo, SessionConfig, SupervisionSession
from sim_worker.disturbance import DisturbanceConfig
from sim_worker.episode import EpisodeSpec, run_episode
from sim_worker.replay import ReplayMismatch
from tests.fakes import ChunkPolicy, PointEnv, ScriptedModes, SessionLink

SPEC = EpisodeSpec("libero_spatial", 0, 0, seed=7)
MODES = [ExecutionMode.EXECUTE, ExecutionMode.RETRY, ExecutionMode.EXECUTE, ExecutionMode.REPAIR]


def supervised(tmp_path, goal_x=0.35):
    link = SessionLink(ScriptedModes(MODES))
    record = run_episode(PointEnv(max_steps=90, goal_x=goal_x), ChunkPolicy(0.3), SPEC, DisturbanceConfig(), link)
    path = record.save(tmp_path)
    return json.loads(json.dumps(record.summary())), path, link.sessions[0]


def fresh_session():
    return SupervisionSession(
        EpisodeInfo(SPEC.episode_id, SPEC.task_id), SessionConfig(), PolicyHolder(AlwaysExecutePolicy())
    )


def test_the_replay_gives_the_live_scores_at_every_nominal_step_and_decision(tmp_path):
    from experiments.quality_replay import replay_episode

    row, path, live = supervised(tmp_path)
    assert row["success"] and row["recovery_steps"] > 0 and [d["mode"] for d in row["decisions"]] == ["RETRY", "REPAIR"]
    with np.load(path) as arrays:
        scores = replay_episode(row, arrays, fresh_session())
    steps, q_local, q_global = zip(*live.series, strict=True)
    np.testing.assert_array_equal(scores.t, steps)  # nominal steps only: the rollbacks' are skipped
    np.testing.assert_array_equal(scores.q_local, q_local)
    np.testing.assert_array_equal(scores.q_global, q_global)
    assert [(d["nominal_step"], d["mode"], d["q_local"]) for d in scores.decisions] == [
        (d.nominal_step, d.mode.name, d.q_local) for d in live.decisions
    ]
    assert len(scores.decisions) > len(row["decisions"])  # the EXECUTE decisions too
    assert (scores.recoveries, scores.recovery_steps, scores.steps) == (2, row["recovery_steps"], row["steps"])


def test_a_decision_row_the_replay_does_not_reproduce_is_refused(tmp_path):
    from experiments.quality_replay import replay_episode

    row, path, _ = supervised(tmp_path)
    row["decisions"][0]["q_local"] += 0.01  # as if recorded with another library or settings
    with np.load(path) as arrays, pytest.raises(ReplayMismatch, match="nominal step 10"):
        replay_episode(row, arrays, fresh_session())
    row, path, _ = supervised(tmp_path)
    row["decisions"][1]["nominal_step"] = 12  # no decision is made there
    with np.load(path) as arrays, pytest.raises(ReplayMismatch, match=r"not replayed"):
        replay_episode(row, arrays, fresh_session())


def test_the_teacher_replays_through_the_same_steps(tmp_path):
    """sim_worker.teacher rebuilds imitation data with this replay: one actor observation per
    decision, the live modes as labels."""
    from agentic_exec.method.session import ReferenceCache
    from sim_worker.teacher import replay

    link = SessionLink(ScriptedModes(MODES))
    env, policy = PointEnv(max_steps=90, goal_x=0.35), ChunkPolicy(0.3)
    record = run_episode(env, policy, SPEC, DisturbanceConfig(), link, explore=True)
    row = json.loads(json.dumps(record.summary()))
    config = SessionConfig()
    with np.load(record.save(tmp_path)) as arrays:
        taught = replay(row, arrays, "chunky", config, ReferenceCache(None, config.quality))
    live = link.sessions[0].decisions
    assert taught.modes.tolist() == [int(d.mode) for d in live]
    np.testing.assert_array_equal(taught.obs, np.stack([d.actor_obs for d in live]))

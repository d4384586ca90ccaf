"""The frozen policy without self-recovery, the oracle supervisor and the headroom command on
real LIBERO episodes.

Slow: each test builds LIBERO envs (~5 s) and runs a few episodes (~5 s each on a CPU).
"""

from __future__ import annotations

import json

import numpy as np
import pytest

from services.backends.scripted.backend import ScriptedBackend
from services.backends.scripted.phases import Phase
from sim_worker.env import LiberoEnv, LiberoEnvConfig
from sim_worker.episode import episode_seed
from sim_worker.rollout import RolloutConfig, run_rollout

pytestmark = pytest.mark.slow

TASK = ("libero_spatial", 0)


def run_expert(env: LiberoEnv, recover: bool, episode: int) -> dict:
    """One unsupervised episode; what happened after the first grasp that closed on nothing."""
    suite, task = TASK
    seed = episode_seed(0, suite, task, episode)
    obs, _ = env.reset(seed=seed, options={"init_state": episode, "episode_id": "e"})
    expert = ScriptedBackend(recover=recover)
    expert.reset("e", f"{suite}/{task}", seed)
    missed_at, held_after, phases_after, success = None, False, [], False
    for t in range(env.max_steps):
        obs, _, terminated, truncated, info = env.step(expert.infer(obs)[0])
        if missed_at is None and env.facts.misses:
            missed_at = t
        elif missed_at is not None:
            held_after |= env.facts.facts().holding
            phases_after.append(expert.debug_state("e")["phase"])
        if terminated or truncated:
            success = info["success"]
            break
    return {
        "missed_at": missed_at,
        "held_after": held_after,
        "phases_after": phases_after,
        "success": success,
        "failure": env.facts.classify("success" if success else "budget"),
        "replans": expert.debug_state("e")["replans"],
    }


def test_without_recovery_a_missed_grasp_is_never_regrasped():
    """Under recover=false, find an episode whose grasp closes on nothing (the simulator's contacts
    say so, not the expert); from then on the expert never holds the bowl again, never goes back to
    reaching for it, and the episode fails as a missed grasp. (The closed-loop expert reopens at
    once, see test_scripted_expert.py.)"""
    env = LiberoEnv(LiberoEnvConfig(*TASK, privileged=True))
    try:
        for episode in range(8):
            outcome = run_expert(env, recover=False, episode=episode)
            if outcome["missed_at"] is not None:
                break
        else:
            pytest.fail("no grasp closed on nothing in 8 episodes at the default noise")
    finally:
        env.close()
    assert not outcome["success"] and outcome["failure"] == "missed_grasp"
    assert not outcome["held_after"] and outcome["replans"] == 0
    # It carried the phantom bowl on (and, once it let go of it, held still); it never reopened
    # to reach for the real one.
    blind = {Phase.CLOSE, Phase.LIFT, Phase.TRANSPORT, Phase.LOWER, Phase.RELEASE, Phase.RETREAT}
    assert set(outcome["phases_after"]) <= blind and Phase.LIFT in outcome["phases_after"]


@pytest.mark.parametrize("task", [4, 9], ids=["from-the-drawer", "from-the-cabinet-top"])
def test_a_bowl_placed_lower_than_it_started_has_not_fallen(task):
    """libero_spatial 4 and 9 take the bowl from a drawer and a cabinet top down onto the plate,
    0.16-0.23 m below where it started: the scripted expert succeeds and no step counts the bowl
    as fallen (the oracle would RESET there), while a bowl pushed below the table would."""
    env = LiberoEnv(LiberoEnvConfig("libero_spatial", task, privileged=True))
    seed = episode_seed(0, "libero_spatial", task, 0)
    obs, _ = env.reset(seed=seed, options={"init_state": 0, "episode_id": "e"})
    expert = ScriptedBackend(noise=0.0)
    expert.reset("e", f"libero_spatial/{task}", seed)
    fallen, success = [], False
    for _ in range(env.max_steps):
        obs, _, terminated, truncated, info = env.step(expert.infer(obs)[0])
        fallen.append(env.facts.facts().fallen)
        if terminated or truncated:
            success = info["success"]
            break
    start = float(env.facts._start_z[0])
    final = float(env.facts._heights()[0])
    assert success and start - final > 0.15, (start, final)
    assert not any(fallen)
    env.facts._rest_z += 1.0  # the same bowl a metre below the surface the objects rest on
    assert env.facts.facts().fallen
    env.close()


def test_obstacles_are_the_objects_and_fixtures_no_subgoal_names():
    """libero_spatial 0 (the black bowl between the plate and the ramekin onto the plate): the
    other bowl, the cookies, the ramekin, the stove and the cabinet are obstacles; the goal's
    bowl and plate, the table and the robot are not. An episode of the expert touches none."""
    import mujoco
    import numpy as np

    env = LiberoEnv(LiberoEnvConfig(*TASK, privileged=True))
    try:
        obs, _ = env.reset(seed=0, options={"init_state": 0, "episode_id": "e"})
        model, facts = env.raw.sim.model._model, env.facts

        def roots(mask) -> set[str]:
            bodies = model.body_rootid[model.geom_bodyid[np.flatnonzero(mask)]]
            return {mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_BODY, b) for b in bodies}

        assert roots(facts._obstacles) == {
            f"{name}_main"
            for name in ("akita_black_bowl_2", "cookies_1", "glazed_rim_porcelain_ramekin_1", "flat_stove_1")
        } | {"wooden_cabinet_1_main"}
        assert roots(facts._robot) == {"robot0_base"} and not (facts._robot & facts._obstacles).any()
        expert = ScriptedBackend()
        expert.reset("e", "libero_spatial/0", 0)
        touched = 0
        for _ in range(60):
            obs, *_ = env.step(expert.infer(obs)[0])
            touched = max(touched, env.facts.facts().obstacle_steps)
        assert touched == 0
    finally:
        env.close()


def test_the_oracle_rolls_back_where_always_execute_lets_the_miss_stand(tmp_path):
    """The same episodes under always-execute and the oracle: the oracle triggers recoveries
    (rollbacks that reach their target, then a fresh attempt), always-execute none."""
    common = dict(
        suite=TASK[0],
        tasks=[TASK[1]],
        episodes=4,
        workers=0,
        backend_options={"recover": False},
        save_episodes=False,
    )
    rows = {}
    for supervisor in ("always-execute", "oracle"):
        run_rollout(RolloutConfig(**common, supervisor=supervisor, run_dir=tmp_path / supervisor), progress=False)
        lines = (tmp_path / supervisor / "episodes.jsonl").read_text().splitlines()
        rows[supervisor] = {r["episode_id"]: r for r in map(json.loads, lines)}
    assert rows["oracle"].keys() == rows["always-execute"].keys()
    assert all(not r["decisions"] for r in rows["always-execute"].values())
    recoveries = [d for r in rows["oracle"].values() for d in r["decisions"] if d["mode"] in ("RETRY", "REPAIR")]
    assert recoveries, "the oracle never intervened in 4 episodes of a policy that cannot recover"
    assert any(d.get("rollback") == "reached" for d in recoveries)
    failed = [r for r in rows["always-execute"].values() if not r["success"]]
    assert all(r["failure"] for r in failed) and all(not r["failure"] for r in rows["oracle"].values() if r["success"])


@pytest.mark.parametrize(
    "recovery",
    [{}, {"skip_pushed": True}, {"skip_pushed": True, "posture": "joints"}],
    ids=["papers-rule", "skip-pushed", "joint-posture"],
)
def test_oracle_push_rolls_back_to_before_each_push_at_the_first_decision_after_it(tmp_path, recovery):
    """Pushed episodes under `oracle-push`: the first non-EXECUTE decision of each is a RETRY taken
    within one decision interval (5 nominal steps) of the push's end, and its target is a pose
    the arm held before the push began; with recovery gripper "as-before" the servo holds the
    gripper command the policy gave at that step. The same with skip_pushed, which the real
    supervisor takes from the run's recovery settings; with posture "joints" a reached rollback
    has also put every joint back within 0.05 rad of the target step's posture."""
    from sim_worker.disturbance import DisturbanceConfig
    from sim_worker.run_dir import RunDir

    cfg = RolloutConfig(
        suite=TASK[0], tasks=[TASK[1]], episodes=2, workers=0, backend_options={"recover": False},
        # a push at step 55 of 220: its last step (59) is a decision step, the case that needs care
        disturbance=DisturbanceConfig(enabled=True, window=(0.25, 0.25)), supervisor="oracle-push",
        recovery={"gripper": "as-before", **recovery}, run_dir=tmp_path / "run",
    )  # fmt: skip
    run_rollout(cfg, progress=False)
    rows = [json.loads(line) for line in (tmp_path / "run" / "episodes.jsonl").read_text().splitlines()]
    assert len(rows) == 2
    for row in rows:
        start = row["disturbed_at"]
        assert start == 55
        first = row["decisions"][0]
        assert first["mode"] == "RETRY" and start + 5 <= first["step"] < start + 5 + 5, (start, first)
        assert first["rollback"] in ("reached", "budget")
        # the target is the pose of a step before the push: its q_agg beats the pushed ones
        episode = np.load(RunDir(tmp_path / "run").episode_file(row))
        before = episode["proprio"][: start + 1, :3]
        distance = np.linalg.norm(before - np.array(first["target_pos"]), axis=1)
        assert distance.min() < 1e-3
        # proprio[k] is the state after step k - 1, the step whose command the target keeps
        commanded = float(np.clip(episode["actions"][int(np.argmin(distance)) - 1, 6], -1, 1))
        servo = episode["recovery"] & (np.arange(len(episode["recovery"])) >= start + 5)
        assert servo.any() and np.allclose(episode["actions"][servo, 6], commanded)
        if recovery.get("posture") == "joints":
            assert first["rollback"] == "reached", first
            joints = episode["proprio"][:, 9:16]
            end = first["step"] + 1 + first["rollback_steps"]
            assert np.abs(joints[end] - joints[int(np.argmin(distance))]).max() <= 0.05 + 1e-6


def test_headroom_end_to_end_on_a_tiny_configuration(tmp_path):
    from experiments.grid import FrozenPolicy
    from experiments.headroom import HeadroomConfig, run_headroom

    cfg = HeadroomConfig(
        frozen=[FrozenPolicy.parse("scripted-no-recovery=scripted,recover=false")],
        tasks={"libero_spatial": [0]},
        episodes=2,
        max_steps=40,
        workers=0,
        run_dir=tmp_path / "run",
        output=tmp_path / "docs" / "headroom.md",
    )
    summary = run_headroom(cfg, progress=False)
    rows = summary["rows"]
    assert [(r["setting"], r["supervisor"]) for r in rows] == [
        (s, p) for s in ("standard", "disturbance") for p in ("always-execute", "threshold", "oracle")
    ]
    assert all(r["episodes"] == 2 and sum(r["failures"].values()) == 2 - r["successes"] for r in rows)
    assert all("delta" in r for r in rows if r["supervisor"] != "always-execute")
    text = cfg.output.read_text()
    assert "| scripted-no-recovery | disturbance | oracle | " in text and "libero_spatial/0" in text
    assert "--frozen scripted-no-recovery=scripted,recover=false" in text and "--max-steps 40" in text
    assert cfg.output.with_suffix(".png").stat().st_size > 0
    assert len(json.loads(cfg.output.with_suffix(".json").read_text())["rows"]) == 6

    # Resumed: nothing is run again, the report is the same.
    logs = sorted(cfg.run_dir.rglob("episodes.jsonl"))
    before = [p.read_text() for p in logs]
    again = run_headroom(cfg, progress=False)
    assert [p.read_text() for p in logs] == before
    assert [r["successes"] for r in again["rows"]] == [r["successes"] for r in rows]

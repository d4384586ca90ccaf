"""The supervised episode loop on a fake environment: directives, rollback, queue drop, and the
Reset with a fresh attempt seed after a rollback (no LIBERO, no gRPC)."""

from __future__ import annotations

import numpy as np
import pytest

from agentic_exec.contract import STATE, ExecutionMode, Pose
from sim_worker.disturbance import DisturbanceConfig
from sim_worker.episode import EpisodeSpec, attempt_seed, run_episode
from sim_worker.supervision import Directive
from tests.fakes import HOME, ChunkPolicy, PointEnv


class ScriptedLink:
    """A supervisor that answers each K-th nominal step with the next scripted mode."""

    decision_interval = 5

    def __init__(self, modes):
        self.modes = list(modes)
        self.streams = []

    def open(self, episode_id, task_id, low_level_policy, seed, explore=False):
        stream = _Stream(self, explore)
        self.streams.append(stream)
        return stream


class _Stream:
    oracle_facts = False

    def __init__(self, link, explore):
        self.link, self.explore = link, explore
        self.records, self.nominal, self.ended = [], 0, None
        self.oracle_facts = getattr(link, "oracle_facts", False)
        self.facts = []
        self.pushed = []

    def step(self, step, proprio, action, contact, recovery, privileged=None, oracle=None, pushed=False):
        self.records.append((step, recovery, privileged))
        self.facts.append(oracle)
        self.pushed.append(pushed)
        if recovery:
            return None
        self.nominal += 1
        if self.nominal % self.link.decision_interval:
            return None
        mode = self.link.modes.pop(0) if self.link.modes else ExecutionMode.EXECUTE
        target = Pose.of([0.0, 0.0, 0.0], HOME) if mode in (ExecutionMode.RETRY, ExecutionMode.REPAIR) else None
        gripper = getattr(self.link, "gripper", None) if target is not None else None
        joints = getattr(self.link, "joints", None) if target is not None else None
        return Directive(self.nominal, step, mode, target, 0.5, 0.5, 7, gripper=gripper, joints=joints)

    def end(self, success, reason):
        self.ended = (success, reason)

    def cancel(self):
        self.ended = "cancelled"


SPEC = EpisodeSpec("fake", 0, 0, seed=1234)


def test_without_decisions_the_policy_runs_to_the_budget():
    policy = ChunkPolicy()
    record = run_episode(PointEnv(max_steps=20), policy, SPEC, DisturbanceConfig())
    assert record.steps == 20 and record.end_reason == "budget" and not record.recovery.any()
    assert policy.infers == 5 and policy.resets == [(SPEC.episode_id, SPEC.seed)]


def test_the_servo_holds_the_gripper_a_directive_asks_for_else_opens_it():
    for asked, held in ((None, -1.0), (0.75, 0.75)):
        link = ScriptedLink([ExecutionMode.RETRY])
        link.gripper = asked
        record = run_episode(PointEnv(max_steps=40), ChunkPolicy(), SPEC, DisturbanceConfig(), supervisor=link)
        assert record.recovery.any()
        assert np.all(record.actions[record.recovery, 6] == held)


def test_a_posture_rollback_holds_the_posture_for_its_steps_and_gives_the_controller_its_own_back():
    class PostureEnv(PointEnv):
        def __init__(self, **kw):
            super().__init__(**kw)
            self.held, self.calls = None, []

        def hold_posture(self, joints):
            self.held = None if joints is None else np.array(joints)
            self.calls.append((self.step_count, self.held))

        def _obs(self):
            obs = super()._obs()
            # the joints follow the posture held, so the rollback can be reached
            obs.state[STATE["joint_pos"]] = self.held if self.held is not None else 0.0
            return obs

    link = ScriptedLink([ExecutionMode.RETRY])
    link.joints = np.full(7, 0.3)
    env = PostureEnv(max_steps=60)
    record = run_episode(env, ChunkPolicy(), SPEC, DisturbanceConfig(), supervisor=link)
    (start, held), (end, released) = env.calls
    np.testing.assert_array_equal(held, np.full(7, 0.3))
    assert released is None and start == 5
    assert record.recovery[start:end].all() and not record.recovery[end:].any()
    # a plain environment cannot hold a posture: said at the directive, before the rollback moves
    link = ScriptedLink([ExecutionMode.RETRY])
    link.joints = np.full(7, 0.3)
    with pytest.raises(ValueError, match="cannot hold one"):
        run_episode(PointEnv(max_steps=60), ChunkPolicy(), SPEC, DisturbanceConfig(), supervisor=link)


def test_a_retry_rolls_back_drops_the_queue_and_restarts_the_policy_with_a_fresh_seed():
    policy, link = ChunkPolicy(), ScriptedLink([ExecutionMode.EXECUTE, ExecutionMode.RETRY])
    record = run_episode(PointEnv(max_steps=60), policy, SPEC, DisturbanceConfig(), supervisor=link)
    (decision,) = record.decisions
    assert decision["mode"] == "RETRY" and decision["step"] == 9 and decision["rollback"] == "reached"
    # the rollback servo took the arm back toward x = 0 in recovery steps, sent as such
    rollback = record.recovery.nonzero()[0]
    assert rollback[0] == 10 and len(rollback) == decision["rollback_steps"] > 0
    assert record.proprio[rollback[-1] + 1][0] < 0.01
    stream = link.streams[0]
    assert [r[1] for r in stream.records].count(True) == len(rollback)
    # 10 nominal steps = 2.5 chunks: the half-used chunk was dropped, so inference resumed
    # right after the rollback, from a freshly reset policy with a different, derived seed
    assert policy.resets == [(SPEC.episode_id, SPEC.seed), (SPEC.episode_id, attempt_seed(SPEC.seed, 1))]
    assert attempt_seed(SPEC.seed, 1) != SPEC.seed
    assert policy.infers == 3 + (record.steps - 10 - len(rollback) + 3) // 4
    assert stream.ended == (False, "budget")


def test_every_attempt_gets_its_own_reproducible_seed():
    seeds = [attempt_seed(99, a) for a in range(4)]
    assert seeds[0] == 99 and len(set(seeds)) == 4
    assert seeds == [attempt_seed(99, a) for a in range(4)]


def test_reset_ends_the_episode_as_a_failure():
    link = ScriptedLink([ExecutionMode.RESET])
    record = run_episode(PointEnv(), ChunkPolicy(), SPEC, DisturbanceConfig(), supervisor=link)
    assert record.end_reason == "reset" and not record.success and record.steps == 5
    assert link.streams[0].ended == (False, "reset")


def test_training_episodes_send_the_critic_state_with_every_step():
    link = ScriptedLink([])
    run_episode(PointEnv(max_steps=10), ChunkPolicy(), SPEC, DisturbanceConfig(), supervisor=link, explore=True)
    stream = link.streams[0]
    assert stream.explore and all(r[2] is not None and r[2].shape == (3,) for r in stream.records)
    link = ScriptedLink([])
    run_episode(PointEnv(max_steps=10), ChunkPolicy(), SPEC, DisturbanceConfig(), supervisor=link)
    assert all(r[2] is None for r in link.streams[0].records)


def test_success_ends_the_episode_and_reports_it():
    link = ScriptedLink([])
    record = run_episode(PointEnv(goal_x=0.3), ChunkPolicy(), SPEC, DisturbanceConfig(), supervisor=link)
    assert record.success and record.end_reason == "success" and link.streams[0].ended == (True, "success")


def test_recorded_episodes_keep_every_steps_demo_observation_and_sim_state(tmp_path):
    import numpy as np

    record = run_episode(PointEnv(max_steps=12), ChunkPolicy(), SPEC, DisturbanceConfig(), record=True)
    assert record.observations["ee_pos"].shape == (12, 3) and record.sim_states.shape == (12, 4)
    # Row t is the observation the action of step t was taken from.
    np.testing.assert_allclose(record.observations["ee_pos"][1:], record.proprio[1:-1, :3])
    np.testing.assert_array_equal(record.sim_states[:, 0], np.arange(12))
    with np.load(record.save(tmp_path)) as z:
        np.testing.assert_array_equal(z["obs.joint_states"], record.observations["joint_states"])
        assert z["sim_states"].shape == (12, 4)
    assert run_episode(PointEnv(max_steps=3), ChunkPolicy(), SPEC, DisturbanceConfig()).observations is None


def test_the_trackers_oracle_facts_reach_the_supervisor_unchanged_through_a_push():
    from agentic_exec.contract import OracleFacts

    class Tracker:
        noted: list[bool] = []

        def facts(self):
            return OracleFacts(misses=2)

        def classify(self, reason):
            return reason

        def note_disturbance(self, disturbed):
            self.noted.append(disturbed)

    env = PointEnv(max_steps=40)
    env.facts = Tracker()
    link = ScriptedLink([])
    link.oracle_facts = True
    push = DisturbanceConfig(enabled=True, window=(0.25, 0.25))  # steps 10-14 of 40
    run_episode(env, ChunkPolicy(), SPEC, push, supervisor=link)
    stream = link.streams[0]
    assert len(stream.facts) == len(stream.records) > 14  # every nominal step, the push included
    assert all(f == OracleFacts(misses=2) for f in stream.facts)  # the tracker's facts, nothing added
    # the loop told the tracker which steps the push replaced, one call per control step
    assert [t for t, d in enumerate(env.facts.noted) if d] == [10, 11, 12, 13, 14]
    # and the supervisor which steps were pushed, on their records
    assert [step for (step, _, _), p in zip(stream.records, stream.pushed, strict=True) if p] == [10, 11, 12, 13, 14]

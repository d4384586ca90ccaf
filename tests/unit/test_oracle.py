"""The oracle supervisor on synthetic facts: its decisions, the facts' way through a session and
the gRPC messages, and the failure classification of the worker's FactTracker (no LIBERO)."""

from __future__ import annotations

import numpy as np
import pytest

from agentic_exec.contract import ExecutionMode, OracleFacts
from agentic_exec.method.by_name import make_policy
from agentic_exec.method.oracle import OracleConfig, OraclePolicy
from agentic_exec.method.policies import PolicyHolder
from agentic_exec.method.session import EpisodeInfo, SessionConfig, SessionError, StepRecord, SupervisionSession
from agentic_exec.v1 import supervisor_pb2
from services.supervisor.servicer import step_from_proto
from sim_worker.oracle import STALL_STEPS, FactTracker
from tests.unit.test_session import trajectory

E, RETRY, REPAIR, RESET = ExecutionMode.EXECUTE, ExecutionMode.RETRY, ExecutionMode.REPAIR, ExecutionMode.RESET
OBS = np.zeros(20 * 25, np.float32)


def decide(policy: OraclePolicy, state, **facts) -> ExecutionMode:
    mode, log_prob, value = policy.act(OBS, False, np.random.default_rng(0), state, oracle=OracleFacts(**facts))
    assert (log_prob, value) == (0.0, 0.0)
    return mode


def test_nominal_execution_is_left_alone():
    policy = OraclePolicy()
    state = policy.new_state()
    assert decide(policy, state, holding=True, contact_steps=40, still_steps=3, progress=0, subgoals=1) is E
    assert decide(policy, state) is E


def test_a_missed_grasp_retries_once_per_miss():
    policy = OraclePolicy()
    state = policy.new_state()
    assert decide(policy, state, misses=1, closed_empty=True) is RETRY
    assert decide(policy, state, misses=1) is E  # the same miss does not trigger twice
    assert decide(policy, state, misses=2) is RETRY
    assert decide(policy, state, misses=2, misplaced=1) is RETRY  # let go off the target


def test_a_drop_or_a_collision_repairs():
    policy = OraclePolicy()
    state = policy.new_state()
    assert decide(policy, state, drops=1) is REPAIR
    assert decide(policy, state, drops=1, contact_steps=9) is E
    assert decide(policy, state, drops=1, contact_steps=10) is REPAIR
    assert decide(policy, state, drops=1, contact_steps=10, holding=True) is E  # carrying presses on the wrist


def test_a_stall_retries_then_repairs_unless_progress_was_made():
    policy = OraclePolicy()
    state = policy.new_state()
    assert decide(policy, state, still_steps=29) is E
    assert decide(policy, state, still_steps=30) is RETRY
    assert decide(policy, state, still_steps=30) is REPAIR  # the retry did not help
    state = policy.new_state()
    decide(policy, state, still_steps=30, progress=0)
    assert decide(policy, state, still_steps=30, progress=1) is RETRY  # a subgoal got done in between


def test_a_fallen_object_resets_and_the_recovery_budget_is_bounded():
    policy = OraclePolicy(OracleConfig(max_recoveries=2))
    state = policy.new_state()
    assert decide(policy, state, misses=1) is RETRY
    assert decide(policy, state, misses=2) is RETRY
    assert decide(policy, state, misses=3) is E  # budget spent
    assert decide(policy, state, misses=3, fallen=True) is RESET


def test_oracle_push_retries_once_at_the_first_decision_after_a_push_ends():
    policy = make_policy("oracle-push")
    assert policy.kind == "oracle-push" and policy.config.after_push
    state = policy.new_state()
    assert decide(policy, state, disturbed_steps=2, disturbed=True) is E  # a rollback now would be pushed too
    assert decide(policy, state, disturbed_steps=5) is RETRY  # over: back while the horizon has the poses before it
    assert decide(policy, state, disturbed_steps=5) is E  # the same push does not trigger twice
    state = policy.new_state()  # a decision at the push's last step (a push starting at a multiple of K)
    assert decide(policy, state, disturbed_steps=5, disturbed=True, misses=1) is E  # not even for a miss
    assert decide(policy, state, disturbed_steps=5, misses=1) is RETRY
    plain = OraclePolicy()  # the headroom table's oracle has no such rule
    assert decide(plain, plain.new_state(), disturbed_steps=5) is E
    tracker = FactTracker("libero_spatial/0")
    for pushed in (False, True, True, False):
        tracker.note_disturbance(pushed)
        tracker.update(np.zeros(3), 0.08, False)
    assert (tracker.facts().disturbed_steps, tracker.facts().disturbed) == (2, False)
    tracker.reset(None)
    assert tracker.facts().disturbed_steps == 0


def test_without_facts_it_refuses_and_make_policy_knows_it():
    policy = make_policy("oracle")
    assert isinstance(policy, OraclePolicy) and policy.reads_oracle_facts and policy.describe()["diagnostic"]
    with pytest.raises(ValueError, match="OracleFacts"):
        policy.act(OBS, False, np.random.default_rng(0), policy.new_state())
    with pytest.raises(ValueError, match="oracle"):
        make_policy("orakel")


def test_facts_reach_the_oracle_through_a_session_and_its_targets_are_the_usual_ones():
    sess = SupervisionSession(EpisodeInfo("ep", "libero_spatial/0"), SessionConfig(), PolicyHolder(OraclePolicy()))
    proprio, actions = trajectory(20)
    decisions = []
    for t in range(20):
        facts = OracleFacts(misses=1 if t >= 12 else 0)
        decision = sess.step(StepRecord(t, proprio[t], actions[t], oracle=facts))
        if decision is not None:
            decisions.append(decision)
    assert [d.mode for d in decisions] == [E, E, RETRY, E]
    target = decisions[2].target
    assert target is not None and not target.fallback  # chosen by recovery.select_target, as for any policy
    step = len(proprio)
    with pytest.raises(SessionError, match="oracle facts"):
        for t in range(step, step + 5):
            sess.step(StepRecord(t, proprio[-1], actions[-1]))


def test_facts_survive_the_wire():
    facts = OracleFacts(
        holding=True,
        misses=2,
        drops=1,
        fallen=False,
        contact_steps=3,
        still_steps=4,
        progress=1,
        subgoals=2,
        misplaced=1,
        disturbed_steps=5,
        disturbed=True,
    )
    message = supervisor_pb2.StepRecord(step=3, oracle=supervisor_pb2.OracleFacts(**facts.__dict__))
    from agentic_exec.tensor import encode_tensor

    message.proprio.CopyFrom(encode_tensor(np.zeros(16, np.float32)))
    message.action.CopyFrom(encode_tensor(np.zeros(7, np.float32)))
    assert step_from_proto(message).oracle == facts
    message.ClearField("oracle")
    assert step_from_proto(message).oracle is None
    assert not step_from_proto(message).pushed
    message.pushed = True
    assert step_from_proto(message).pushed


def test_failure_classification_of_the_tracker():
    tracker = FactTracker("libero_spatial/0")  # no env: no grasps, only motion and fingers
    assert tracker.classify("success") == "" and tracker.classify("reset") == "reset"
    for _ in range(5):
        tracker.update(np.zeros(3), 0.0, False)  # fingers shut, nothing held, the arm still
    assert tracker.misses == 1 and tracker.facts().closed_empty
    assert tracker.classify("budget") == "missed_grasp"
    tracker.reset(None)
    for t in range(STALL_STEPS + 1):
        tracker.update(np.zeros(3), 0.078, t > 30)  # open and still: stalled
    assert tracker.classify("budget") == "stalled" and tracker.facts().contact_steps == STALL_STEPS - 30
    tracker.reset(None)
    for t in range(10):
        tracker.update(np.array([0.01 * t, 0.0, 0.0]), 0.078, False)  # moving: still at work
    assert tracker.classify("budget") == "budget" and tracker.misses == 0


def test_the_episode_loop_sends_facts_only_when_asked_and_classifies_failures():
    from sim_worker.disturbance import DisturbanceConfig
    from sim_worker.episode import EpisodeSpec, run_episode
    from tests.fakes import ChunkPolicy, PointEnv
    from tests.unit.test_episode_loop import ScriptedLink

    spec = EpisodeSpec("fake", 0, 0, seed=1)
    for asks in (False, True):
        link = ScriptedLink([])
        link.oracle_facts = asks
        record = run_episode(_fact_env(width=0.078), ChunkPolicy(), spec, DisturbanceConfig(), supervisor=link)
        sent = link.streams[0].facts
        assert all(isinstance(f, OracleFacts) for f in sent) if asks else not any(sent)
        assert record.failure == "budget" and record.summary()["failure"] == "budget"  # moving until the end
    with pytest.raises(ValueError, match="FactTracker"):
        run_episode(PointEnv(max_steps=20), ChunkPolicy(), spec, DisturbanceConfig(), supervisor=link)


def test_headroom_settings_are_checked_up_front():
    from experiments.grid import FrozenPolicy, parse_tasks
    from experiments.headroom import HeadroomConfig, command_line, diffusion_policy

    assert parse_tasks("libero_spatial:0-2,libero_object:0,2") == {"libero_spatial": [0, 1, 2], "libero_object": [0, 2]}
    policy = FrozenPolicy.parse("no-recovery=scripted,recover=false,noise=0.01")
    assert policy.options == {"recover": False, "noise": 0.01} and FrozenPolicy.parse(policy.spec()) == policy
    with pytest.raises(ValueError, match="frozen policy nope: unknown backend"):
        HeadroomConfig(frozen=[FrozenPolicy.parse("nope=nosuchbackend")])
    with pytest.raises(ValueError, match="unknown supervisors"):
        HeadroomConfig(supervisors=["always-execute", "orakel"])
    with pytest.raises(ValueError, match="NAME=BACKEND"):
        FrozenPolicy.parse("scripted")
    cfg = HeadroomConfig(run_dir="r", episodes=30)
    assert command_line(cfg) == "agentic-exec headroom --episodes 30"
    with_diffusion = cfg.frozen + [diffusion_policy("ckpt/policy.safetensors")]
    assert "--diffusion-checkpoint ckpt/policy.safetensors" in command_line(
        cfg.model_copy(update={"frozen": with_diffusion})
    )


def test_facts_pack_into_a_row_and_back():
    facts = OracleFacts(holding=True, closed_empty=False, misses=2, drops=1, fallen=True, contact_steps=7,
                        still_steps=31, progress=1, subgoals=2, misplaced=3, obstacle_steps=4)  # fmt: skip
    row = facts.to_row()
    assert row.dtype == np.int32 and row.shape == (len(OracleFacts.__dataclass_fields__),)
    assert OracleFacts.from_row(row) == facts
    assert OracleFacts.from_row(OracleFacts().to_row()) == OracleFacts()


def test_training_episodes_keep_the_facts_of_every_record_for_labelling_later():
    """explore saves one facts row per step record (what the oracle would have read there),
    whether or not the supervisor asked for facts; without explore nothing is kept."""
    from sim_worker.disturbance import DisturbanceConfig
    from sim_worker.episode import EpisodeSpec, run_episode
    from tests.fakes import ChunkPolicy
    from tests.unit.test_episode_loop import ScriptedLink

    spec = EpisodeSpec("fake", 0, 0, seed=1)
    shut = _fact_env(width=0.0)  # fingers shut on nothing: a miss
    record = run_episode(shut, ChunkPolicy(), spec, DisturbanceConfig(), supervisor=ScriptedLink([]), explore=True)
    assert record.oracle_facts.shape == (record.critic.shape[0], len(OracleFacts.__dataclass_fields__))
    rows = [OracleFacts.from_row(r) for r in record.oracle_facts]
    assert rows[0].misses == 0 and rows[-1].misses == 1 and rows[-1].closed_empty
    plain = run_episode(_fact_env(width=0.0), ChunkPolicy(), spec, DisturbanceConfig(), supervisor=ScriptedLink([]))
    assert plain.oracle_facts is None


def _fact_env(width: float):
    """A 20-step point env with a FactTracker fed the finger `width` at every step, and a
    3-entry critic vector (for explore)."""
    from tests.fakes import PointEnv

    class FactEnv(PointEnv):
        def __init__(self):
            super().__init__(max_steps=20)
            self.facts = FactTracker("libero_spatial/0")

        def step(self, action):
            out = super().step(action)
            self.facts.update(self.pos, width, False)
            return out

        def critic_state(self):
            return np.zeros(3, np.float32)

    return FactEnv()

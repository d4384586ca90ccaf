"""The supervisor's plain core: one session (history, decisions, observation, targets), the
agentic policies, checkpoints, the policy holder's hot swap, the session registry and settings."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import safetensors.torch
import torch

from agentic_exec.contract import STATE, ExecutionMode
from agentic_exec.method.by_name import make_policy
from agentic_exec.method.network import ROW_DIM, CheckpointError, NetworkConfig, load_checkpoint
from agentic_exec.method.policies import (
    AgenticPolicy,
    AlwaysExecutePolicy,
    LearnedPolicy,
    PolicyHolder,
    ThresholdConfig,
    ThresholdPolicy,
)
from agentic_exec.method.references import ReferenceLibrary, Trajectory
from agentic_exec.method.session import EpisodeInfo, SessionConfig, SessionError, StepRecord, SupervisionSession
from services.supervisor.server import SupervisorSettings
from services.supervisor.sessions import SessionRegistry

K, L = 5, 20
OBS_DIM = L * ROW_DIM
SMALL = NetworkConfig(obs_dim=OBS_DIM, actor_hidden=(16, 16), critic_hidden=(16,))


def trajectory(n: int, stall_from: int | None = None, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """proprio [n, 16] (pose after each step) and actions [n, 7]: the arm tracks 80 % of a steady
    +x command, then (from `stall_from`) stands still while still being commanded."""
    rng = np.random.default_rng(seed)
    actions = np.zeros((n, 7), np.float32)
    actions[:, 0] = 0.5
    actions[:, 1] = rng.normal(0, 0.05, n)
    proprio = np.zeros((n, 16), np.float32)
    pos = np.array([0.0, 0.0, 1.0])
    for t in range(n):
        if stall_from is None or t < stall_from:
            pos = pos + 0.8 * 0.05 * actions[t, :3] + rng.normal(0, 1e-4, 3)
        proprio[t, :3] = pos
        proprio[t, 3] = 1.0
        proprio[t, 7:9] = 0.04, -0.04
        proprio[t, 9:] = t * 0.01
    return proprio, actions


class Scripted(AgenticPolicy):
    """Returns the given modes in turn (then the last one forever); counts its calls."""

    kind = "scripted"

    def __init__(self, *modes: ExecutionMode, version: int = 0):
        self.modes, self.version, self.calls = list(modes) or [ExecutionMode.EXECUTE], version, 0

    def act(self, obs, explore, rng, state=None, privileged=None, oracle=None):
        self.calls += 1
        mode = self.modes[min(self.calls - 1, len(self.modes) - 1)]
        return mode, -0.5, 0.25


def session(policy: AgenticPolicy | None = None, holder: PolicyHolder | None = None, **info) -> SupervisionSession:
    holder = holder or PolicyHolder(policy or AlwaysExecutePolicy())
    fields = {"episode_id": "ep", "task_id": "libero_spatial/0", **info}
    return SupervisionSession(EpisodeInfo(**fields), SessionConfig(), holder)


def feed(sess: SupervisionSession, proprio, actions, recovery_at=(), start: int = 0, contact=None):
    """Feed the steps (inserting a recovery step before each index in `recovery_at`); returns
    [(control step, decision)] for the steps that decided."""
    out, step = [], start
    for t in range(len(proprio)):
        if t in recovery_at:
            record = StepRecord(step, proprio[t] + 0.3, -actions[t], recovery=True)
            assert sess.step(record) is None
            step += 1
        c = bool(contact[t]) if contact is not None else False
        decision = sess.step(StepRecord(step, proprio[t], actions[t], contact=c))
        if decision is not None:
            out.append((step, decision))
        step += 1
    return out


# --- the session ------------------------------------------------------------------------------


def test_a_decision_comes_exactly_at_every_kth_nominal_step():
    proprio, actions = trajectory(37)
    sess = session()
    decisions = feed(sess, proprio, actions, recovery_at={3, 4, 11, 20})
    assert [d.nominal_step for _, d in decisions] == [5, 10, 15, 20, 25, 30, 35]
    # the control steps are shifted by the recovery steps inserted before them
    assert [step for step, _ in decisions] == [6, 11, 17, 22, 28, 33, 38]
    assert all(d.step == step for step, d in decisions)
    assert (sess.steps, sess.nominal_steps) == (41, 37)


def test_recovery_steps_stay_out_of_quality_history_and_observation():
    proprio, actions = trajectory(30, stall_from=12)
    plain, interrupted = session(), session()
    ref = feed(plain, proprio, actions)
    got = feed(interrupted, proprio, actions, recovery_at={2, 7, 8, 9, 16, 23})
    assert len(ref) == len(got) == 6
    for (_, a), (_, b) in zip(ref, got, strict=True):
        np.testing.assert_array_equal(a.actor_obs, b.actor_obs)
        assert (a.q_local, a.q_global, a.nominal_step) == (b.q_local, b.q_global, b.nominal_step)
    assert interrupted.monitor.step == 30
    assert len(interrupted.history) == 30
    # the history poses are the nominal ones only (recovery poses were offset by 0.3)
    np.testing.assert_allclose([e.pose.pos for e in interrupted.history.last(30)], proprio[:, :3], atol=1e-6)
    assert len(interrupted.series) == 30


def test_observation_layout_and_zero_padding_before_l_steps():
    proprio, actions = trajectory(25)
    sess = session()
    decisions = feed(sess, proprio, actions)
    first = decisions[0][1].actor_obs
    assert first.shape == (OBS_DIM,) and first.dtype == np.float32
    rows = first.reshape(L, ROW_DIM)
    assert not rows[: L - K].any()  # the missing oldest rows are zeros
    np.testing.assert_array_equal(rows[L - K :, :16], proprio[:K])
    np.testing.assert_array_equal(rows[L - K :, 16:23], actions[:K])
    series = np.array(list(sess.series))
    np.testing.assert_allclose(rows[L - K :, 23:], series[:K, 1:], rtol=1e-6)
    assert decisions[0][1].q_local == pytest.approx(rows[-1, 23])
    # after 25 steps: the last 20, oldest first
    last = decisions[-1][1].actor_obs.reshape(L, ROW_DIM)
    np.testing.assert_array_equal(last[:, :16], proprio[5:25])
    np.testing.assert_allclose(last[:, 23:], series[5:25, 1:], rtol=1e-6)


def _best(q_agg: np.ndarray, allowed: np.ndarray) -> int:
    """Index of the highest q_agg among `allowed`, latest on ties."""
    idx = np.flatnonzero(allowed)
    return int(idx[::-1][np.argmax(q_agg[idx][::-1])])


def test_retry_target_is_the_best_q_agg_of_the_last_m_nominal_steps():
    proprio, actions = trajectory(40, stall_from=22)
    sess = session(Scripted(ExecutionMode.EXECUTE, *[ExecutionMode.RETRY] * 7))
    decisions = feed(sess, proprio, actions, recovery_at={30, 31})
    series = np.array(list(sess.series))
    q_agg = 0.5 * series[:, 1] + 0.5 * series[:, 2]
    for _, d in decisions[1:]:
        n = d.nominal_step
        window = np.zeros(40, bool)
        window[max(n - 15, 0) : n] = True
        best = _best(q_agg, window)
        assert d.mode == ExecutionMode.RETRY and not d.target.fallback
        np.testing.assert_allclose(d.target.pose.pos, proprio[best, :3], atol=1e-6)
        np.testing.assert_allclose(d.target.pose.quat, proprio[best, 3:7], atol=1e-6)
    assert decisions[0][1].target is None  # EXECUTE has none


def test_repair_target_is_the_best_contact_free_of_the_last_n():
    proprio, actions = trajectory(40, stall_from=25)
    contact = np.zeros(40, bool)
    contact[18:] = True
    sess = session(Scripted(ExecutionMode.REPAIR))
    decisions = feed(sess, proprio, actions, contact=contact)
    series = np.array(list(sess.series))
    q_agg = 0.5 * series[:, 1] + 0.5 * series[:, 2]
    d = decisions[-1][1]
    allowed = np.zeros(40, bool)
    allowed[10:40] = ~contact[10:40]
    np.testing.assert_allclose(d.target.pose.pos, proprio[_best(q_agg, allowed), :3], atol=1e-6)


def test_pushed_records_reach_the_history_and_skip_pushed_keeps_their_poses_out_of_a_retry():
    proprio, actions = trajectory(40)
    pushed = set(range(32, 37))
    targets = {}
    for skip in (False, True):
        config = SessionConfig(recovery={"skip_pushed": skip})
        holder = PolicyHolder(Scripted(ExecutionMode.RETRY))
        sess = SupervisionSession(EpisodeInfo("ep", "libero_spatial/0"), config, holder)
        for t in range(40):
            decision = sess.step(StepRecord(t, proprio[t], actions[t], pushed=t in pushed))
        assert [e.step for e in sess.history.last(30) if e.pushed] == sorted(pushed)
        targets[skip] = decision.target.entry.step
    series = np.array(list(sess.series))
    q_agg = 0.5 * series[:, 1] + 0.5 * series[:, 2]
    allowed = np.zeros(40, bool)
    allowed[25:32] = True  # the last 15 nominal steps, up to the push
    assert targets[True] == _best(q_agg, allowed) < 32


def test_protocol_errors_are_precise_and_leave_the_session_usable():
    proprio, actions = trajectory(3)
    sess = session()
    with pytest.raises(SessionError, match="step 1 out of order, expected 0"):
        sess.step(StepRecord(1, proprio[0], actions[0]))
    with pytest.raises(SessionError, match=r"step 0: proprio has shape \[15\], expected \[16\]"):
        sess.step(StepRecord(0, proprio[0][:15], actions[0]))
    bad = actions[0].copy()
    bad[2] = np.nan
    with pytest.raises(SessionError, match="step 0: action has non-finite values"):
        sess.step(StepRecord(0, proprio[0], bad))
    assert sess.step(StepRecord(0, proprio[0], actions[0])) is None
    with pytest.raises(SessionError, match="step 0 out of order, expected 1"):
        sess.step(StepRecord(0, proprio[0], actions[0]))
    assert sess.end("finished", True, "success")
    assert not sess.end("cancelled")
    with pytest.raises(SessionError, match="after the episode finished"):
        sess.step(StepRecord(1, proprio[1], actions[1]))
    with pytest.raises(SessionError, match="episode_id is empty"):
        session(episode_id="")


# --- policies ---------------------------------------------------------------------------------


def _obs(q_local: float, q_global: float, command: float = 0.5) -> np.ndarray:
    rows = np.zeros((L, ROW_DIM), np.float32)
    rows[:, 16] = command
    rows[:, 23], rows[:, 24] = q_local, q_global
    return rows.reshape(-1)


def test_always_execute_never_intervenes():
    policy, rng = AlwaysExecutePolicy(), np.random.default_rng(0)
    for q in (1.0, 0.5, 0.0):
        assert policy.act(_obs(q, q), True, rng) == (ExecutionMode.EXECUTE, 0.0, 0.0)


def test_threshold_rule_retries_then_repairs_then_resets():
    rule, rng = ThresholdPolicy(), np.random.default_rng(0)
    state = rule.new_state()
    modes = [rule.act(_obs(ql, 0.8), False, rng, state)[0] for ql in (0.9, 0.88, 0.4, 0.4, 0.4, 0.4, 0.42, 0.4, 0.4)]
    E, T, P, S = ExecutionMode.EXECUTE, ExecutionMode.RETRY, ExecutionMode.REPAIR, ExecutionMode.RESET
    # q_agg 0.6 < t1: RETRY; cooldown; the RETRY did not help: REPAIR; cooldown; REPAIR; cooldown; RESET
    assert modes == [E, E, T, E, P, E, P, E, S]
    # severe (q_agg < t2) goes straight to REPAIR; recovered quality ends the streak
    fresh = rule.new_state()
    assert rule.act(_obs(0.2, 0.5), False, rng, fresh)[0] == P
    assert rule.act(_obs(0.9, 0.9), False, rng, fresh)[0] == E and fresh.failed_recoveries == 0
    # low quality while the frozen policy commands no translation (e.g. closing the gripper): no rollback
    assert rule.act(_obs(0.3, 0.8, command=0.0), False, rng, rule.new_state())[0] == E
    with pytest.raises(ValueError, match="repair_below"):
        ThresholdConfig(retry_below=0.3, repair_below=0.5)


def test_threshold_rule_in_a_session_retries_when_quality_drops():
    proprio, actions = trajectory(60, stall_from=20)
    rule = ThresholdPolicy(ThresholdConfig(retry_below=0.7))  # no library here: q_global stays 1
    decisions = feed(session(rule), proprio, actions)
    modes = [d.mode for _, d in decisions]
    first_retry = modes.index(ExecutionMode.RETRY)
    assert set(modes[:4]) == {ExecutionMode.EXECUTE}  # nominal motion: no intervention
    assert decisions[first_retry][1].q_local < 0.4 and 20 < decisions[first_retry][1].nominal_step <= 45
    # quality has been falling for the whole window: the best of the last M is its oldest step
    retry = decisions[first_retry][1]
    assert retry.target.entry.step == retry.nominal_step - 15
    assert ExecutionMode.REPAIR in modes[first_retry:]  # the RETRY did not help: escalate


def _biased(probs, seed=0, privileged_dim=0, version=0) -> LearnedPolicy:
    cfg = NetworkConfig(obs_dim=OBS_DIM, privileged_dim=privileged_dim, actor_hidden=(16, 16), critic_hidden=(16,))
    policy = LearnedPolicy.random(cfg, seed=seed, policy_version=version)
    last = policy.network.actor[-1]
    with torch.no_grad():
        last.weight.zero_()
        last.bias.copy_(torch.log(torch.tensor(probs, dtype=torch.float32)))
    return policy


def test_learned_policy_samples_when_exploring_and_takes_the_argmax_otherwise():
    probs = [0.5, 0.3, 0.15, 0.05]
    policy, rng, obs = _biased(probs), np.random.default_rng(1), _obs(0.8, 0.8)
    greedy = {policy.act(obs, False, rng)[0] for _ in range(50)}
    assert greedy == {ExecutionMode.EXECUTE}
    draws = [policy.act(obs, True, rng) for _ in range(4000)]
    counts = np.bincount([int(m) for m, _, _ in draws], minlength=4) / len(draws)
    np.testing.assert_allclose(counts, probs, atol=0.03)
    with torch.no_grad():
        dist = policy.network.distribution(torch.from_numpy(obs).unsqueeze(0))
    for mode, log_prob, _ in draws[:20]:
        assert log_prob == pytest.approx(math.log(probs[mode]), abs=1e-5)
        assert log_prob == pytest.approx(float(dist.log_prob(torch.tensor([int(mode)]))[0]), abs=1e-6)

    # the session's seed makes the draws reproducible
    def run(seed):
        gen = np.random.default_rng(seed)
        return [policy.act(obs, True, gen)[0] for _ in range(20)]

    assert run(7) == run(7) != run(8)


def test_critic_value_needs_its_privileged_input():
    plain = LearnedPolicy.random(SMALL, seed=3)
    obs = _obs(0.8, 0.8)
    value = plain.act(obs, False, None)[2]
    asym = _biased([0.25] * 4, privileged_dim=3)
    priv = np.array([0.1, -0.2, 0.3], np.float32)
    with torch.no_grad():
        assert value != 0.0 and value == pytest.approx(float(plain.network.value(torch.from_numpy(obs)[None])[0]))
        want = float(asym.network.value(torch.from_numpy(obs)[None], torch.from_numpy(priv)[None])[0])
    assert asym.act(obs, False, None)[2] == 0.0  # deployment: no privileged state, no value
    assert asym.act(obs, False, None, privileged=priv)[2] == pytest.approx(want)
    with pytest.raises(ValueError, match="privileged vector has 2 entries, the critic expects 3"):
        asym.act(obs, False, None, privileged=priv[:2])


# --- checkpoints --------------------------------------------------------------------------------


def test_checkpoint_round_trip(tmp_path):
    policy = LearnedPolicy.random(SMALL, seed=5, policy_version=7, notes={"task": "libero_10/4"})
    path = policy.save_checkpoint(tmp_path / "ckpt" / "policy.safetensors")
    loaded = make_policy(str(path), obs_dim=OBS_DIM, decision_interval=K, history_length=L)
    assert isinstance(loaded, LearnedPolicy) and loaded.version == 7
    assert loaded.meta.network == SMALL and loaded.meta.notes == {"task": "libero_10/4"}
    for name, tensor in policy.network.state_dict().items():
        torch.testing.assert_close(loaded.network.state_dict()[name], tensor)
    obs = np.random.default_rng(0).normal(size=OBS_DIM).astype(np.float32)
    assert loaded.act(obs, False, None) == policy.act(obs, False, None)
    header = json.loads(safetensors.safe_open(str(path), "pt").metadata()["agentic_exec"])
    assert header["format"] == "agentic-exec/agentic-policy" and header["format_version"] == 2
    assert {"network", "policy_version", "decision_interval", "history_length", "created"} <= set(header)
    assert header["network"]["actor_hidden"] == [16, 16] and header["network"]["privileged_dim"] == 0


def test_bad_checkpoints_are_refused_clearly(tmp_path):
    good = LearnedPolicy.random(SMALL).save_checkpoint(tmp_path / "good.safetensors")
    with pytest.raises(CheckpointError, match="obs_dim is 500, this supervisor needs 250"):
        load_checkpoint(good, obs_dim=250)
    with pytest.raises(CheckpointError, match="decision_interval is 5, this supervisor needs 10"):
        load_checkpoint(good, decision_interval=10)
    junk = tmp_path / "junk.safetensors"
    junk.write_bytes(b"\x00\x01 not a checkpoint")
    with pytest.raises(CheckpointError, match="not a safetensors file"):
        load_checkpoint(junk)
    bare = tmp_path / "bare.safetensors"
    safetensors.torch.save_file({"w": torch.zeros(2)}, str(bare))
    with pytest.raises(CheckpointError, match="not a policy checkpoint"):
        load_checkpoint(bare)
    tensors = safetensors.torch.load_file(str(good))
    header = json.loads(safetensors.safe_open(str(good), "pt").metadata()["agentic_exec"])
    future = tmp_path / "future.safetensors"
    safetensors.torch.save_file(tensors, str(future), {"agentic_exec": json.dumps({**header, "format_version": 99})})
    with pytest.raises(CheckpointError, match="version 99"):
        load_checkpoint(future)
    header["network"]["actor_hidden"] = [32, 16]
    lying = tmp_path / "lying.safetensors"
    safetensors.torch.save_file(tensors, str(lying), {"agentic_exec": json.dumps(header)})
    with pytest.raises(CheckpointError, match="weights do not match"):
        load_checkpoint(lying)
    with pytest.raises(FileNotFoundError):
        load_checkpoint(tmp_path / "missing.safetensors")
    with pytest.raises(ValueError, match="always-execute, threshold"):
        make_policy("always_execute")


def test_every_policy_name_makes_the_policy_of_that_name():
    from agentic_exec.contract import POLICY_NAMES

    assert [make_policy(name).kind for name in POLICY_NAMES] == list(POLICY_NAMES)


def test_hot_swap_takes_effect_at_the_next_decision_of_a_live_session(tmp_path):
    executor = _biased([0.97, 0.01, 0.01, 0.01], version=1)
    retrier = _biased([0.01, 0.97, 0.01, 0.01], version=2).save_checkpoint(tmp_path / "v2.safetensors")
    holder = PolicyHolder(executor, obs_dim=OBS_DIM, decision_interval=K, history_length=L)
    sess = session(holder=holder)
    proprio, actions = trajectory(20)
    before = feed(sess, proprio[:7], actions[:7])
    assert [(d.mode, d.policy_version) for _, d in before] == [(ExecutionMode.EXECUTE, 1)]
    with pytest.raises(CheckpointError):  # a bad file leaves the current policy in place
        holder.load_checkpoint(
            LearnedPolicy.random(NetworkConfig(obs_dim=50), history_length=2).save_checkpoint(tmp_path / "x")
        )
    assert holder.load_checkpoint(retrier) == 2
    after = feed(sess, proprio[7:], actions[7:], start=7)
    assert [(d.nominal_step, d.mode, d.policy_version) for _, d in after] == [
        (10, ExecutionMode.RETRY, 2),
        (15, ExecutionMode.RETRY, 2),
        (20, ExecutionMode.RETRY, 2),
    ]
    info = holder.describe()
    assert (holder.name, holder.version, info["version"], info["swaps"]) == ("learned", 2, 2, 1)
    assert info["source"].endswith("v2.safetensors")


# --- registry and settings --------------------------------------------------------------------


def test_registry_tracks_live_and_finished_sessions():
    registry = SessionRegistry(SessionConfig(), PolicyHolder(Scripted(ExecutionMode.RETRY)), max_finished=2)
    proprio, actions = trajectory(10)
    sessions = [registry.open(EpisodeInfo(f"ep{i}", "libero_goal/1", "pi0")) for i in range(3)]
    with pytest.raises(SessionError, match="'ep1' already has a live session"):
        registry.open(EpisodeInfo("ep1", "libero_goal/1"))
    for _, d in feed(sessions[0], proprio, actions):
        registry.record_decision(d.mode, d.latency_ms)
    registry.close(sessions[0], "finished", True, "success")
    registry.close(sessions[0], "cancelled")  # idempotent
    registry.close(sessions[1], "finished", False, "budget")
    registry.close(sessions[2], "cancelled")
    assert registry.live_count() == 0
    assert [s.episode_id for s in registry.snapshots()] == ["ep2", "ep1"]  # bounded, newest first
    stats = registry.stats()
    assert (stats.sessions.total, stats.sessions.finished, stats.sessions.cancelled) == (3, 2, 1)
    assert (stats.successes, stats.failures, stats.decisions["RETRY"]) == (1, 1, 2)  # counts outlive the record
    assert stats.decision_latency_ms.p50 is not None and stats.to_dict()["sessions"]["live"] == 0
    again = registry.open(EpisodeInfo("ep1", "libero_goal/1"))  # a finished id may be reused
    detail = registry.snapshot("ep1")
    assert detail is not None and detail.status == "live" and detail.quality == []
    feed(again, proprio, actions)
    detail = registry.snapshot("ep1").to_dict()
    assert len(detail["quality"]) == 10 and [d["mode"] for d in detail["decisions"]] == ["RETRY", "RETRY"]
    assert detail["recoveries"] == {"RETRY": 2, "REPAIR": 0, "RESET": 0} and detail["last_mode"] == "RETRY"
    assert registry.snapshot("nobody") is None


def test_sessions_use_the_tasks_reference_library_and_warn_once_without_one(tmp_path, caplog):
    refs = []
    for seed in range(3):
        proprio, actions = trajectory(60, seed=seed)
        start = proprio[:1].copy()
        start[0, :3] -= 0.8 * 0.05 * actions[0, :3]
        refs.append(Trajectory(np.vstack([start, proprio]).astype(float), actions.astype(float), True))
    ReferenceLibrary.build(refs, policy="pi0", suite="libero_spatial", task_index=0).save(tmp_path)
    registry = SessionRegistry(SessionConfig(references_dir=tmp_path), PolicyHolder(AlwaysExecutePolicy()))
    with_library = registry.open(EpisodeInfo("a", "libero_spatial/0", "pi0"))
    assert with_library.library is not None and with_library.monitor.c == with_library.library.c
    proprio, actions = trajectory(60, stall_from=15, seed=9)
    feed(with_library, proprio, actions)
    assert with_library.q_global < 0.9  # a stall is far from every successful reference
    caplog.set_level("WARNING")
    for i in range(3):
        assert registry.open(EpisodeInfo(f"b{i}", "libero_spatial/1", "pi0")).library is None
    assert len([r for r in caplog.records if "no reference library" in r.getMessage()]) == 1


def test_settings_read_the_environment_once_and_validate():
    env = {
        "AGENTIC_EXEC_SUPERVISOR_PORT": "6000",
        "AGENTIC_EXEC_SUPERVISOR_POLICY": "threshold",
        "AGENTIC_EXEC_SUPERVISOR_QUALITY": '{"lam": 0.7}',
        "AGENTIC_EXEC_SUPERVISOR_API_TOKEN": "s3cret",
        "AGENTIC_EXEC_SUPERVISOR_REST_PORT": "none",
        "OTHER": "ignored",
    }
    settings = SupervisorSettings.from_env(env, port=7000, host=None)
    assert (settings.port, settings.policy, settings.rest_port) == (7000, "threshold", None)
    assert settings.session_config().quality.lam == 0.7
    assert settings.api_token.get_secret_value() == "s3cret" and "s3cret" not in repr(settings)
    with pytest.raises(ValueError, match="unknown setting AGENTIC_EXEC_SUPERVISOR_PORTT"):
        SupervisorSettings.from_env({"AGENTIC_EXEC_SUPERVISOR_PORTT": "1"})
    with pytest.raises(ValueError, match="unknown QualityConfig fields"):
        SupervisorSettings(quality={"lambda": 0.5})
    with pytest.raises(ValueError, match="retry_horizon"):
        SupervisorSettings(recovery={"retry_horizon": 40})


def test_as_before_rollbacks_carry_the_targets_gripper_command_over_the_wire():
    from agentic_exec.method.recovery import RecoveryConfig
    from services.supervisor.servicer import directive_from_decision
    from sim_worker.supervision import SupervisorError, directive_from_proto

    proprio, actions = trajectory(10)
    actions[:, 6] = np.linspace(-1.0, 1.0, 10)  # a gripper command that differs at every step
    for gripper in ("open", "as-before"):
        config = SessionConfig(recovery=RecoveryConfig(gripper=gripper))
        sess = SupervisionSession(
            EpisodeInfo("ep", "libero_spatial/0"), config, PolicyHolder(Scripted(ExecutionMode.RETRY))
        )
        (_, decision), *_ = feed(sess, proprio, actions)
        wire = directive_from_proto(directive_from_decision(decision))
        if gripper == "open":
            assert decision.target.gripper is None and wire.gripper is None  # the worker opens it
        else:
            step = decision.target.entry.step
            assert wire.gripper == pytest.approx(actions[step, 6]) and wire.gripper == decision.target.gripper
    message = directive_from_decision(decision)
    message.target_gripper = float("nan")
    with pytest.raises(SupervisorError, match="target_gripper"):
        directive_from_proto(message)


def test_posture_rollbacks_carry_the_targets_joint_posture_over_the_wire():
    from agentic_exec.method.recovery import RecoveryConfig
    from agentic_exec.tensor import encode_tensor
    from services.supervisor.servicer import directive_from_decision
    from sim_worker.supervision import SupervisorError, directive_from_proto

    proprio, actions = trajectory(10)
    proprio[:, STATE["joint_pos"]] = np.linspace(0.0, 0.9, 10)[:, None]  # a posture per step
    for posture in ("pose", "joints"):
        config = SessionConfig(recovery=RecoveryConfig(posture=posture))
        holder = PolicyHolder(Scripted(ExecutionMode.RETRY))
        sess = SupervisionSession(EpisodeInfo("ep", "libero_spatial/0"), config, holder)
        (_, decision), *_ = feed(sess, proprio, actions)
        wire = directive_from_proto(directive_from_decision(decision))
        if posture == "pose":
            assert decision.target.joints is None and wire.joints is None
        else:
            expected = proprio[decision.target.entry.step, STATE["joint_pos"]]
            np.testing.assert_allclose(wire.joints, expected, rtol=1e-6)
    message = directive_from_decision(decision)
    message.target_joints.CopyFrom(encode_tensor(np.full(7, np.inf, np.float32)))
    with pytest.raises(SupervisorError, match="target_joints"):
        directive_from_proto(message)

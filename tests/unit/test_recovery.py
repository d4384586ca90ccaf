import math

import numpy as np
import pytest

from agentic_exec.contract import ExecutionMode, Pose
from agentic_exec.method.recovery import NominalHistory, RecoveryConfig, select_target
from agentic_exec.rotations import quat_mul, rotation_error
from sim_worker.rollback import Rollback, RollbackConfig, reached, servo_action

HOME = np.array([1.0, 0.0, 0.0, 0.0])  # gripper down, (x, y, z, w)


def axis_angle_quat(vector) -> np.ndarray:
    """(x, y, z, w) of the rotation by |vector| about vector."""
    vector = np.asarray(vector, dtype=float)
    angle = float(np.linalg.norm(vector))
    if angle == 0:
        return np.array([0.0, 0.0, 0.0, 1.0])
    return np.concatenate([np.sin(angle / 2) * vector / angle, [np.cos(angle / 2)]])


def history_from(q_aggs, contacts=None, pushed=()) -> NominalHistory:
    history = NominalHistory(30)
    contacts = contacts if contacts is not None else [False] * len(q_aggs)
    for step, (q, c) in enumerate(zip(q_aggs, contacts, strict=True)):
        history.append(step, [0.01 * step, 0.0, 1.0], HOME, q, c, pushed=step in pushed)
    return history


def test_modes_have_the_wire_values():
    assert [int(m) for m in ExecutionMode] == [0, 1, 2, 3]
    assert [m.name for m in ExecutionMode] == ["EXECUTE", "RETRY", "REPAIR", "RESET"]


def test_retry_picks_the_best_of_the_last_m_steps_only():
    q = [0.5] * 40
    q[20] = 0.99  # inside the last 30 but not the last 15
    q[30] = 0.9  # the best of the last 15
    target = select_target(history_from(q), ExecutionMode.RETRY, RecoveryConfig())
    assert target.entry.step == 30 and target.entry.q_agg == 0.9
    np.testing.assert_allclose(target.pose.pos, [0.30, 0.0, 1.0])
    assert target.mode is ExecutionMode.RETRY and not target.fallback


def test_repair_picks_the_best_contact_free_step_of_the_last_n():
    q = [0.5] * 40
    q[5] = 1.0  # best overall, but outside the last 30 (the ring buffer has dropped it)
    q[12] = 0.8  # best contact-free inside the last 30, outside the last 15
    q[35] = 0.95  # better, but in contact
    contacts = [False] * 40
    contacts[35] = True
    contacts[25:] = [True] * 15
    history = history_from(q, contacts)
    assert len(history) == 30 and history.last(30)[0].step == 10
    target = select_target(history, ExecutionMode.REPAIR, RecoveryConfig())
    assert target.entry.step == 12 and not target.entry.contact
    # RETRY ignores contact and sees only the last 15
    assert select_target(history, ExecutionMode.RETRY, RecoveryConfig()).entry.step == 35


def test_repair_without_a_contact_free_step_falls_back_as_configured():
    history = history_from([0.3, 0.9, 0.5], [True, True, True])
    target = select_target(history, ExecutionMode.REPAIR, RecoveryConfig())
    assert target.fallback and target.entry.step == 0  # the oldest step
    assert select_target(history, ExecutionMode.REPAIR, RecoveryConfig(repair_fallback="none")) is None


def test_skip_pushed_takes_the_target_from_before_the_push():
    q = [0.5] * 40
    q[27] = 0.7  # the best step before the push, inside the last 15
    q[33] = 0.99  # the push drove the arm here (steps 30-34) and its q_agg stayed high
    q[38] = 0.95  # the policy going on from the displaced pose
    history = history_from(q, pushed=range(30, 35))
    skip = RecoveryConfig(skip_pushed=True)
    assert select_target(history, ExecutionMode.RETRY, RecoveryConfig()).entry.step == 33  # the paper's rule
    assert select_target(history, ExecutionMode.RETRY, skip).entry.step == 27
    contacts = [False] * 40
    contacts[27] = True
    history = history_from(q, contacts, pushed=range(30, 35))
    assert select_target(history, ExecutionMode.REPAIR, skip).entry.step == 29  # the best contact-free before


def test_skip_pushed_without_a_step_before_the_push_keeps_the_unpushed_ones():
    q = [0.5] * 20
    q[2], q[8] = 0.9, 0.8
    after = history_from(q, pushed=range(0, 5))  # the horizon starts in the push
    assert select_target(after, ExecutionMode.RETRY, RecoveryConfig(skip_pushed=True)).entry.step == 8
    every = history_from([0.5, 0.9, 0.5], pushed=range(3))
    assert select_target(every, ExecutionMode.RETRY, RecoveryConfig(skip_pushed=True)).entry.step == 1


def test_ties_go_to_the_most_recent_step():
    assert select_target(history_from([0.7, 0.7, 0.7]), ExecutionMode.RETRY, RecoveryConfig()).entry.step == 2
    assert select_target(history_from([0.7, 0.7, 0.2]), ExecutionMode.REPAIR, RecoveryConfig()).entry.step == 1


def test_no_target_for_execute_reset_or_an_empty_history():
    history = history_from([0.5, 0.6])
    assert select_target(history, ExecutionMode.RESET, RecoveryConfig()) is None
    assert select_target(history, ExecutionMode.EXECUTE, RecoveryConfig()) is None
    assert select_target(NominalHistory(), ExecutionMode.RETRY, RecoveryConfig()) is None
    assert select_target(NominalHistory(), ExecutionMode.REPAIR, RecoveryConfig()) is None
    history.clear()
    assert len(history) == 0


def test_recovery_config_is_validated():
    with pytest.raises(ValueError):
        RecoveryConfig(retry_horizon=31, repair_horizon=30)
    with pytest.raises(ValueError):
        RecoveryConfig(repair_fallback="newest")
    with pytest.raises(ValueError, match="gripper"):
        RecoveryConfig(gripper="closed")


def test_the_gripper_is_open_during_a_rollback_unless_asked_for_as_before():
    history = NominalHistory(30)
    for step, (q, grip) in enumerate([(0.2, -1.0), (0.9, 1.0), (0.3, 1.0)]):
        history.append(step, [0.01 * step, 0.0, 1.0], HOME, q, False, gripper=grip)
    assert select_target(history, ExecutionMode.RETRY, RecoveryConfig()).gripper is None  # the worker's open
    as_before = RecoveryConfig(gripper="as-before")
    target = select_target(history, ExecutionMode.RETRY, as_before)
    assert target.entry.step == 1 and target.gripper == 1.0  # closed, as the policy had it at step 1
    assert select_target(history, ExecutionMode.REPAIR, as_before).gripper == 1.0


def test_the_target_carries_its_joint_posture_only_when_asked():
    history = NominalHistory(30)
    for step, q in enumerate([0.2, 0.9, 0.3]):
        history.append(step, [0.01 * step, 0.0, 1.0], HOME, q, False, joints=np.full(7, 0.1 * step))
    assert select_target(history, ExecutionMode.RETRY, RecoveryConfig()).joints is None
    target = select_target(history, ExecutionMode.RETRY, RecoveryConfig(posture="joints"))
    np.testing.assert_array_equal(target.joints, np.full(7, 0.1))  # step 1's posture
    with pytest.raises(ValueError, match="posture"):
        RecoveryConfig(posture="elbow")


def test_a_posture_rollback_is_reached_only_when_every_joint_is_within_tolerance():
    target = Pose.of([0.0, 0.0, 1.0], HOME)
    rollback = Rollback(target, RollbackConfig(joint_tol=0.05), joints=np.zeros(7))
    off = np.zeros(7)
    off[3] = 0.2
    assert rollback.next_action(target, off) is not None  # the pose is there, the elbow is not
    assert rollback.next_action(target, np.full(7, 0.04)) is None and rollback.outcome == "reached"
    with pytest.raises(ValueError, match="joint positions"):
        Rollback(target, joints=np.zeros(7)).next_action(target)
    assert Rollback(target).next_action(target) is None  # without a posture the pose is enough


# --- servo ----------------------------------------------------------------------------------


def test_servo_points_toward_the_target_proportionally():
    pose = Pose.of([0.0, 0.0, 1.0], HOME)
    action = servo_action(pose, Pose.of([0.01, -0.02, 1.0], HOME), RollbackConfig())
    assert action.dtype == np.float32 and action.shape == (7,)
    np.testing.assert_allclose(action[:3], [0.8 * 0.01 / 0.05, -0.8 * 0.02 / 0.05, 0.0], atol=1e-7)
    np.testing.assert_allclose(action[3:6], 0.0, atol=1e-7)
    assert action[6] == -1.0  # gripper open


def test_servo_is_clipped_with_its_direction_kept():
    pose = Pose.of([0.0, 0.0, 1.0], HOME)
    error = np.array([1.0, 0.5, -0.25])
    action = servo_action(pose, Pose.of(pose.pos + error, HOME), RollbackConfig())
    np.testing.assert_allclose(action[:3], 0.8 * error / 1.0, rtol=1e-6)  # largest component at the limit
    full = servo_action(pose, Pose.of(pose.pos + error, HOME), RollbackConfig(max_translation=1.0))
    assert np.max(np.abs(full)) == pytest.approx(1.0)
    assert np.all(np.abs(full) <= 1.0)


def test_servo_rotation_is_the_world_axis_angle_error():
    turn = np.array([0.0, 0.0, 0.1])  # 0.1 rad about world z
    target = Pose.of([0.0, 0.0, 1.0], quat_mul(axis_angle_quat(turn), HOME))
    action = servo_action(Pose.of([0.0, 0.0, 1.0], HOME), target, RollbackConfig())
    np.testing.assert_allclose(action[3:6], 0.8 * turn / 0.5, atol=1e-6)
    flipped = Pose.of(target.pos, -target.quat)  # the same orientation
    np.testing.assert_allclose(servo_action(Pose.of([0.0, 0.0, 1.0], HOME), flipped, RollbackConfig()), action)
    big = Pose.of([0.0, 0.0, 1.0], quat_mul(axis_angle_quat([2.0, 0.0, 0.0]), HOME))
    np.testing.assert_allclose(servo_action(Pose.of([0.0, 0.0, 1.0], HOME), big, RollbackConfig())[3:6], [1, 0, 0])


def test_rotation_error_takes_the_short_way():
    current = axis_angle_quat([0.0, 0.0, 3.0])
    target = axis_angle_quat([0.0, 0.0, -3.0])  # 6 rad one way is 2pi - 6 = 0.283 rad the other
    np.testing.assert_allclose(rotation_error(current, target), [0.0, 0.0, 2 * math.pi - 6.0], atol=1e-9)


def test_reached_checks_position_and_orientation():
    target = Pose.of([0.0, 0.0, 1.0], HOME)
    assert reached(Pose.of([0.009, 0.0, 1.0], HOME), target, 0.01, 0.1)
    assert not reached(Pose.of([0.011, 0.0, 1.0], HOME), target, 0.01, 0.1)
    tilted = quat_mul(axis_angle_quat([0.0, 0.12, 0.0]), HOME)
    assert not reached(Pose.of([0.0, 0.0, 1.0], tilted), target, 0.01, 0.1)
    assert reached(Pose.of([0.0, 0.0, 1.0], tilted), target, 0.01, 0.15)
    assert reached(Pose.of([0.0, 0.0, 1.0], -HOME), target, 0.01, 0.1)


def test_rollback_converges_on_an_ideal_plant_and_respects_its_budget():
    cfg = RollbackConfig()
    target = Pose.of([0.1, -0.05, 0.9], quat_mul(axis_angle_quat([0.0, 0.0, 0.4]), HOME))
    pose = Pose.of([0.0, 0.0, 1.0], HOME)
    rollback = Rollback(target, cfg)
    while (action := rollback.next_action(pose)) is not None:
        # the OSC applies the delta: translation x 0.05 m, world-frame rotation x 0.5 rad
        pose = Pose.of(pose.pos + action[:3] * 0.05, quat_mul(axis_angle_quat(action[3:6] * 0.5), pose.quat))
    assert rollback.outcome == "reached" and rollback.steps < 15
    assert reached(pose, target, cfg.pos_tol, cfg.rot_tol)

    stuck = Rollback(target, RollbackConfig(max_steps=5))
    actions = [stuck.next_action(Pose.of([0.0, 0.0, 1.0], HOME)) for _ in range(8)]
    assert sum(a is not None for a in actions) == 5 and stuck.outcome == "budget"


@pytest.mark.parametrize(
    "kwargs", [{"pos_tol": 0.0}, {"max_steps": 0}, {"max_translation": 1.5}, {"gripper": 2.0}, {"position_gain": -1}]
)
def test_rollback_config_is_validated(kwargs):
    with pytest.raises(ValueError, match="invalid RollbackConfig"):
        RollbackConfig(**kwargs)

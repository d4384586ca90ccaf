import math

import numpy as np
import pytest

from agentic_exec.method.quality import (
    FEATURE_DIM,
    QualityConfig,
    QualityMonitor,
    ema,
    local_score,
    motion_effectiveness,
    motion_smoothness,
    sigmoid,
    window_features,
)
from agentic_exec.method.references import ReferenceLibrary, Trajectory

HOME = (1.0, 0.0, 0.0, 0.0)  # LIBERO's gripper-down orientation, (x, y, z, w)


def path_trajectory(length=150, noise=0.02, seed=0, detour_after=None, tracking=0.9) -> Trajectory:
    """A circle in xy while descending, gripper closing half way; the robot achieves `tracking`
    of each commanded translation. From `detour_after` on it heads off somewhere else."""
    rng = np.random.default_rng(seed)
    phase = np.arange(length) / length
    actions = np.zeros((length, 7))
    actions[:, 0] = 0.5 * np.cos(2 * np.pi * phase)
    actions[:, 1] = 0.5 * np.sin(2 * np.pi * phase)
    actions[:, 2] = -0.2
    actions[:, 6] = np.where(phase > 0.5, 1.0, -1.0)
    actions[:, :3] += rng.normal(0.0, noise, (length, 3))
    if detour_after is not None:
        actions[detour_after:, :3] = [0.0, -0.6, 0.3]
    proprio = np.zeros((length + 1, 16))
    proprio[:, 2], proprio[:, 3] = 1.0, 1.0
    for t in range(length):
        proprio[t + 1, :3] = proprio[t, :3] + actions[t, :3] * 0.05 * tracking
    width = np.where(actions[:, 6] > 0, 0.02, 0.04)
    proprio[1:, 7], proprio[1:, 8] = width, -width
    proprio[0, 7:9] = 0.04, -0.04
    return Trajectory(proprio, actions, True)


def feed(monitor: QualityMonitor, traj: Trajectory):
    out = []
    for t in range(len(traj.actions)):
        p = traj.proprio[t + 1]
        out.append(monitor.update(p[:3], p[3:7], p[7:9], traj.actions[t]))
    return out


def feed_positions(monitor: QualityMonitor, positions, action):
    return [monitor.update(p, HOME, (0.04, -0.04), action) for p in positions]


# --- pure functions ---------------------------------------------------------------------------


def test_stagnation_commanded_motion_without_movement_gives_zero_effectiveness():
    positions = np.zeros((10, 3))
    actions = np.tile([1.0, 0, 0, 0, 0, 0, -1], (10, 1))
    assert motion_effectiveness(positions, actions, 0.05, 1e-3) == 0.0
    assert motion_smoothness(positions, 1e-8) == 1.0  # standing still is smooth; E carries stagnation


def test_steady_straight_motion_achieves_its_commanded_fraction_and_is_smooth():
    actions = np.tile([0.4, 0, 0, 0, 0, 0, -1], (10, 1))  # 0.4 x 5 cm = 2 cm per step
    positions = np.arange(10)[:, None] * np.array([0.02, 0.0, 0.0])
    assert motion_effectiveness(positions, actions, 0.05, 1e-3) == pytest.approx(0.02 / (0.02 + 1e-3))
    assert motion_effectiveness(positions, actions, 0.05, 1e-12) == pytest.approx(1.0)
    # half the commanded motion achieved
    assert motion_effectiveness(positions / 2, actions, 0.05, 1e-12) == pytest.approx(0.5)
    assert motion_smoothness(positions, 1e-8) == pytest.approx(1.0)


def test_jitter_alternating_speeds_lowers_smoothness():
    speeds = np.tile([0.005, 0.025], 5)  # mean 0.015, population variance 0.01^2
    positions = np.concatenate([[0.0], np.cumsum(speeds)])[:, None] * np.array([1.0, 0.0, 0.0])
    expected = 1.0 / (1.0 + 1e-4 / (0.015**2 + 1e-8))
    assert motion_smoothness(positions, 1e-8) == pytest.approx(expected)
    assert expected == pytest.approx(0.6923, abs=1e-4)


def test_pure_functions_accept_a_batch_of_windows():
    rng = np.random.default_rng(0)
    pos, act = rng.normal(size=(4, 10, 3)), rng.normal(size=(4, 10, 7))
    batch = motion_effectiveness(pos, act, 0.05, 1e-3)
    assert batch.shape == (4,)
    assert batch[2] == pytest.approx(motion_effectiveness(pos[2], act[2], 0.05, 1e-3))


def test_window_features_layout_and_quaternion_hemisphere():
    positions = np.array([[0.0, 0.0, 1.0], [0.0, 0.0, 1.0], [0.3, 0.0, 1.0]])
    quats = np.array([[1.0, 0, 0, 0], [-1.0, 0, 0, 0], [1.0, 0, 0, 0]])  # the same rotation, sign flipped
    widths = np.array([0.08, 0.04, 0.0])
    actions = np.array([[0.6, 0.8, 0, 0, 0, 0, -1], [0, 0, 0, 0, 0, 0, 1], [0, 0, 0, 0, 0, 0, 1]])
    z = window_features(positions, quats, widths, actions, 0.05, HOME)
    assert z.shape == (FEATURE_DIM,)
    np.testing.assert_allclose(z[:3], [0.1, 0.0, 1.0])
    np.testing.assert_allclose(z[3:7], [1.0, 0.0, 0.0, 0.0])  # no cancellation from the flip
    assert z[7] == pytest.approx(0.04)
    np.testing.assert_allclose(z[8:15], [0.2, 0.8 / 3, 0, 0, 0, 0, 1 / 3])
    assert z[15] == pytest.approx(0.3)  # net displacement
    assert z[16] == pytest.approx(0.05 / 3)  # mean translation: |(0.6, 0.8, 0)| x 0.05 over 3 steps


# --- local quality in the monitor --------------------------------------------------------------


def test_stagnation_drives_q_local_down_along_the_ema():
    cfg = QualityConfig(c=1.0)
    monitor = QualityMonitor(cfg)
    samples = feed_positions(monitor, np.zeros((40, 3)), [1.0, 0, 0, 0, 0, 0, -1])
    ready = [s for s in samples if s.ready]
    assert len(ready) == 40 - cfg.window + 1
    assert [(s.E, round(s.S, 12)) for s in ready] == [(0.0, 1.0)] * len(ready)
    target = sigmoid(10.0 * (0.6 * 0.0 + 0.4 * 1.0 - 0.5))  # sigmoid(-1) = 0.269
    expected = target + (1.0 - target) * 0.9 ** len(ready)
    assert samples[-1].q_local == pytest.approx(expected)
    assert samples[-1].q_local < 0.3
    assert samples[-1].q_global == 1.0 and math.isnan(samples[-1].d)  # no library


def test_steady_motion_keeps_q_local_high():
    monitor = QualityMonitor(QualityConfig(c=1.0))
    samples = feed_positions(monitor, np.arange(40)[:, None] * [0.02, 0.0, 0.0], [0.4, 0, 0, 0, 0, 0, -1])
    e = 0.02 / 0.021
    target = local_score(e / (e + 1.0), 1.0, monitor.config)
    assert target == pytest.approx(sigmoid(10 * (0.6 * e / (e + 1) + 0.4 - 0.5)))
    last = samples[-1]
    seen_e, seen_s = last.E, last.S
    assert seen_e == pytest.approx(e) and seen_s == pytest.approx(1.0)
    assert samples[-1].q_local > 0.85


def test_warm_up_holds_both_scores_at_one():
    monitor = QualityMonitor(QualityConfig(c=1.0, window=4))
    samples = feed_positions(monitor, np.zeros((4, 3)), [1.0, 0, 0, 0, 0, 0, -1])
    assert [s.ready for s in samples] == [False, False, False, True]
    for s in samples[:3]:
        assert (s.q_local, s.q_global, s.q_agg) == (1.0, 1.0, 1.0)
        assert math.isnan(s.E) and math.isnan(s.S) and s.progress_bin == -1
    assert samples[3].q_local < 1.0


def test_ema_recursion_step_by_step_on_a_tiny_window():
    cfg = QualityConfig(window=3, c=1.0, beta=0.5, k=10.0, b=0.5, w1=0.6, w2=0.4, eps=1e-3, eps_smoothness=1e-8)
    positions = [[0.0, 0, 0], [0.01, 0, 0], [0.03, 0, 0], [0.03, 0, 0]]
    samples = feed_positions(QualityMonitor(cfg), positions, [0.4, 0, 0, 0, 0, 0, -1])  # 2 cm/step commanded

    # step 2: window p0..p2, net 0.03 m over 2 steps, speeds 0.01, 0.02
    e2 = (0.03 / 2) / (0.02 + 1e-3)
    s2 = 1 / (1 + 0.005**2 / (0.015**2 + 1e-8))
    q2 = 0.5 * 1.0 + 0.5 * sigmoid(10 * (0.6 * e2 / (e2 + 1) + 0.4 * s2 - 0.5))
    # step 3: window p1..p3, net 0.02 m, speeds 0.02, 0.0
    e3 = (0.02 / 2) / (0.02 + 1e-3)
    s3 = 1 / (1 + 0.01**2 / (0.01**2 + 1e-8))
    q3 = 0.5 * q2 + 0.5 * sigmoid(10 * (0.6 * e3 / (e3 + 1) + 0.4 * s3 - 0.5))

    seen = [(x.E, x.S) for x in samples[2:]]
    assert seen[0] == (pytest.approx(e2), pytest.approx(s2))
    assert seen[1] == (pytest.approx(e3), pytest.approx(s3))
    assert samples[2].q_local == pytest.approx(q2)
    assert samples[3].q_local == pytest.approx(q3)
    assert samples[3].q_agg == pytest.approx(0.5 * q3 + 0.5 * 1.0)
    assert ema(0.2, 1.0, 0.75) == pytest.approx(0.4)


def test_reset_starts_a_new_episode():
    monitor = QualityMonitor(QualityConfig(c=1.0, window=3))
    feed_positions(monitor, np.zeros((10, 3)), [1.0, 0, 0, 0, 0, 0, -1])
    monitor.reset()
    assert monitor.step == 0 and monitor.q_local == 1.0
    assert not monitor.update([0, 0, 0], HOME, [0.04, -0.04], np.zeros(7)).ready


# --- global quality --------------------------------------------------------------------------


@pytest.fixture(scope="module")
def library() -> ReferenceLibrary:
    refs = [path_trajectory(146 + i % 9, seed=i) for i in range(12)]
    return ReferenceLibrary.build(refs, policy="synthetic", suite="unit", task_index=0)


def test_following_the_references_keeps_q_global_high(library):
    samples = feed(QualityMonitor(library=library), path_trajectory(150, seed=100))
    q_global = np.array([s.q_global for s in samples if s.ready])
    # the calibration puts the median reference distance at exp(-alpha d) = 0.8
    assert q_global.min() > 0.65
    assert q_global.mean() == pytest.approx(0.8, abs=0.06)
    assert samples[-1].progress_bin == 9


def test_leaving_the_references_drops_q_global_but_not_q_local(library):
    samples = feed(QualityMonitor(library=library), path_trajectory(150, seed=101, detour_after=60))
    assert samples[59].q_global > 0.65
    assert samples[80].q_global < 0.2 and samples[-1].q_global < 0.05
    assert samples[-1].d > 5 * library.median_distance
    # it moves smoothly and effectively, just to the wrong place: local quality cannot see it
    assert samples[-1].q_local > 0.85


def test_monitor_matches_the_pure_functions(library):
    traj = path_trajectory(60, noise=0.3, seed=7)
    cfg, w = library.config, library.config.window
    samples = feed(QualityMonitor(library=library), traj)
    reached = traj.proprio[1:]
    for t in (w - 1, 25, 59):
        pos, quat, act = (
            reached[t - w + 1 : t + 1, :3],
            reached[t - w + 1 : t + 1, 3:7],
            traj.actions[t - w + 1 : t + 1],
        )
        widths = reached[t - w + 1 : t + 1, 7] - reached[t - w + 1 : t + 1, 8]
        e = float(motion_effectiveness(pos, act, cfg.action_scale, cfg.eps))
        s = float(motion_smoothness(pos, cfg.eps_smoothness))
        seen_e, seen_s = samples[t].E, samples[t].S
        assert seen_e == pytest.approx(e) and seen_s == pytest.approx(s)
        z = window_features(pos, quat, widths, act, cfg.action_scale, cfg.quat_hemisphere)
        assert samples[t].progress_bin == library.progress_bin(t)
        assert samples[t].d == pytest.approx(library.nearest_distance(z, library.progress_bin(t)))


def test_monitor_takes_calibrated_constants_from_the_library_unless_set(library):
    assert QualityMonitor(library=library).c == library.c
    assert QualityMonitor(library=library).alpha == library.alpha
    overridden = QualityMonitor(QualityConfig(c=2.0, alpha=0.1), library=library)
    assert (overridden.c, overridden.alpha) == (2.0, 0.1)
    with pytest.raises(ValueError, match="window"):
        QualityMonitor(QualityConfig(window=5), library=library)
    with pytest.raises(ValueError, match="k_nn"):
        QualityMonitor(QualityConfig(k_nn=3), library=library)
    with pytest.raises(ValueError, match="c is None"):
        QualityMonitor(QualityConfig())


@pytest.mark.parametrize(
    "kwargs",
    [{"window": 2}, {"beta": 1.5}, {"lam": -0.1}, {"c": 0.0}, {"alpha": -1.0}, {"eps": 0.0}, {"k_nn": 0},
     {"alpha_target_score": 1.0}, {"quat_hemisphere": (0.0, 0.0, 0.0, 0.0)}],
)  # fmt: skip
def test_invalid_config_is_rejected(kwargs):
    with pytest.raises(ValueError, match="invalid QualityConfig"):
        QualityConfig(**kwargs)


def test_config_dict_round_trip():
    cfg = QualityConfig(window=8, c=0.7, quat_hemisphere=(0.0, 0.0, 0.0, 1.0))
    assert QualityConfig.from_dict(cfg.to_dict()) == cfg
    with pytest.raises(ValueError, match="unknown"):
        QualityConfig.from_dict({**cfg.to_dict(), "gamma": 1})


def test_non_finite_input_is_refused_without_touching_the_state():
    monitor = QualityMonitor(QualityConfig(c=1.0, window=3))
    feed_positions(monitor, np.zeros((5, 3)), [1.0, 0, 0, 0, 0, 0, -1])
    before = (monitor.step, monitor.q_local)
    with pytest.raises(ValueError, match="non-finite"):
        monitor.update([0.0, math.nan, 0.0], HOME, [0.04, -0.04], np.zeros(7))
    assert (monitor.step, monitor.q_local) == before
    assert math.isfinite(monitor.update([0.0, 0.0, 0.0], HOME, [0.04, -0.04], np.zeros(7)).q_local)

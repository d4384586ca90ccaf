import numpy as np
import pytest

from sim_worker.disturbance import DisturbanceConfig, DisturbanceSchedule


def test_disabled_schedule_never_touches_actions():
    schedule = DisturbanceSchedule(DisturbanceConfig(enabled=False), budget=220, seed=1)
    action = np.full(7, 0.25, dtype=np.float32)
    assert schedule.start is None
    for step in range(220):
        out, replaced = schedule.apply(step, action)
        assert not replaced and out is action


def test_enabled_schedule_replaces_exactly_duration_consecutive_steps():
    cfg = DisturbanceConfig(enabled=True)
    schedule = DisturbanceSchedule(cfg, budget=220, seed=7)
    action = np.zeros(7, dtype=np.float32)
    replaced_steps = [step for step in range(220) if schedule.apply(step, action)[1]]
    assert replaced_steps == list(range(schedule.start, schedule.start + cfg.duration))


def test_noise_is_uniform_within_magnitude_on_every_dimension():
    cfg = DisturbanceConfig(enabled=True, duration=2000, window=(0.0, 0.0))
    schedule = DisturbanceSchedule(cfg, budget=5000, seed=3)
    noise = np.stack([schedule.apply(s, np.zeros(7))[0] for s in range(cfg.duration)])
    assert noise.shape == (2000, 7)
    assert np.all(np.abs(noise) <= 3.0)
    # every dimension spans most of the range and is centred (a constant or clipped draw fails)
    assert np.all(noise.max(axis=0) > 2.8) and np.all(noise.min(axis=0) < -2.8)
    assert np.all(np.abs(noise.mean(axis=0)) < 0.25)


def test_start_step_is_seeded_and_inside_the_window():
    cfg = DisturbanceConfig(enabled=True, window=(0.1, 0.5))
    starts = [DisturbanceSchedule(cfg, budget=200, seed=s).start for s in range(300)]
    assert starts == [DisturbanceSchedule(cfg, budget=200, seed=s).start for s in range(300)]
    assert min(starts) >= 20 and max(starts) <= 100
    assert len(set(starts)) > 40  # uniform over ~80 values, not a constant


def test_window_never_runs_past_the_budget():
    cfg = DisturbanceConfig(enabled=True, window=(1.0, 1.0))
    schedule = DisturbanceSchedule(cfg, budget=50, seed=0)
    assert schedule.start + cfg.duration <= 50


@pytest.mark.parametrize("kwargs", [{"window": (0.6, 0.2)}, {"window": (-0.1, 0.5)}, {"duration": 0}, {"magnitude": 0}])
def test_bad_config_is_refused(kwargs):
    with pytest.raises(ValueError):
        DisturbanceConfig(enabled=True, **kwargs)


def test_jitter_perturbs_the_arm_outside_the_push_and_leaves_the_push_and_gripper_alone():
    plain = DisturbanceSchedule(DisturbanceConfig(enabled=True), budget=100, seed=3)
    jittered = DisturbanceSchedule(DisturbanceConfig(enabled=True, jitter=0.1), budget=100, seed=3)
    again = DisturbanceSchedule(DisturbanceConfig(enabled=True, jitter=0.1), budget=100, seed=3)
    assert jittered.start == plain.start
    action = np.array([0.0, 0.5, -0.5, 0.0, 0.0, 0.99, -1.0], dtype=np.float32)
    offsets = []
    for step in range(100):
        a, pushed = plain.apply(step, action)
        b, pushed_too = jittered.apply(step, action)
        c, _ = again.apply(step, action)
        assert pushed == pushed_too and np.array_equal(b, c)  # seeded
        if pushed:
            assert np.array_equal(a, b)  # the push's noise is the same draw with or without jitter
        else:
            assert b[6] == -1.0 and np.abs(b).max() <= 1.0 and not np.array_equal(b[:6], action[:6])
            offsets.append(b[:5] - action[:5])
    assert 0.08 < np.std(offsets) < 0.12
    assert np.array_equal(plain.apply(0, action)[0], action)  # no jitter, untouched


def test_jitter_out_of_range_is_refused():
    with pytest.raises(ValueError, match="jitter"):
        DisturbanceConfig(jitter=2.0)
    with pytest.raises(ValueError, match="placement jitter"):
        DisturbanceConfig(placement=0.5)

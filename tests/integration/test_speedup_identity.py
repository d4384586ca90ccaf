"""The speed-ups change no result: stock and fast envs stepped in lockstep agree to the last bit.

For each task a stock env (`speedups=False`) and a fast one run the same episodes side by side:
random actions (beyond [-1, 1] too, so robosuite's clipping is exercised) and the scripted expert,
noise-free to success and noisy (one backend per env, each fed its own env's observations, so a
divergence would also change the actions). After each reset (whose settle steps run through the
same step function) and after every step, `np.array_equal` must hold for qpos, qvel, act, ctrl,
qacc_warmstart (the constraint solver's result), time, sensordata, every raw robosuite observation,
the Observation (state and privileged), reward/terminated/truncated and the info dict (success,
contact, force), the controller's cached arrays and their memory layout, the robot's torques and
recent-value buffers, the gripper's state and the observables' sampling clocks. A diverged state
(a joint speed past the fast path's bound, and past MuJoCo's reset bound) is compared too.

Slow: four LIBERO envs and about 600 lockstep steps plus settle steps: about 30 s of CPU (longer
in wall time on a shared 2-core VM).
"""

from __future__ import annotations

import numpy as np
import pytest

from services.backends.scripted.backend import ScriptedBackend
from sim_worker import speedups
from sim_worker.action_queue import ActionQueue
from sim_worker.env import LiberoEnv, LiberoEnvConfig

pytestmark = pytest.mark.slow

#: (suite, task): two scenes of two suites (tabletop and floor).
TASKS = [("libero_spatial", 0), ("libero_object", 0)]
RANDOM_STEPS = 60
EXPERT_STEPS = 160
#: The noisy expert's episode is cut here: its grasp-and-retry phase, not its end, is the point.
NOISY_EXPERT_STEPS = 80
CONTROLLER_ARRAYS = (
    "ee_pos",
    "ee_ori_mat",
    "ee_pos_vel",
    "ee_ori_vel",
    "joint_pos",
    "joint_vel",
    "J_pos",
    "J_ori",
    "J_full",
    "mass_matrix",
    "torques",
)
ROBOT_BUFFERS = ("recent_qpos", "recent_actions", "recent_torques", "recent_ee_forcetorques", "recent_ee_acc")


@pytest.fixture(scope="module", params=TASKS, ids=lambda t: f"{t[0]}-{t[1]}")
def pair(request):
    if not speedups.enabled_by_environment():
        pytest.skip(f"{speedups.ENV_VAR} switches the speed-ups off")
    suite, task = request.param
    stock = LiberoEnv(LiberoEnvConfig(suite, task, privileged=True, speedups=False))
    fast = LiberoEnv(LiberoEnvConfig(suite, task, privileged=True, speedups=True))
    assert not stock.speedups_active and fast.speedups_active
    yield stock, fast
    stock.close()
    fast.close()


def _reset(env: LiberoEnv, init_state: int, seed: int):
    # LIBERO places fixtures with numpy's global RNG at reset: same seed, same scene.
    np.random.seed(seed)
    return env.reset(options={"init_state": init_state, "episode_id": f"{env.task.task_id}/{init_state}/{seed}"})


def _assert_same(stock: LiberoEnv, fast: LiberoEnv, out_stock, out_fast, where: str) -> None:
    ds, df = stock.raw.sim.data, fast.raw.sim.data
    for name in ("qpos", "qvel", "act", "ctrl", "qacc_warmstart", "sensordata", "time"):
        assert np.array_equal(getattr(ds, name), getattr(df, name)), f"{where}: {name} differs"
    assert stock._raw_obs.keys() == fast._raw_obs.keys()
    for key, value in stock._raw_obs.items():
        assert np.array_equal(value, fast._raw_obs[key]), f"{where}: raw observation {key} differs"
    obs_s, obs_f = out_stock[0], out_fast[0]
    assert np.array_equal(obs_s.state, obs_f.state), f"{where}: Observation.state differs"
    assert obs_s.privileged.keys() == obs_f.privileged.keys()
    for key, value in obs_s.privileged.items():
        assert np.array_equal(value, obs_f.privileged[key]), f"{where}: privileged {key} differs"
    assert out_stock[1:] == out_fast[1:], f"{where}: reward/terminated/truncated/info differ"
    cs, cf = stock.raw.robots[0].controller, fast.raw.robots[0].controller
    for name in CONTROLLER_ARRAYS:
        a, b = getattr(cs, name), getattr(cf, name)
        assert np.array_equal(a, b), f"{where}: controller.{name} differs"
        assert (a.flags.c_contiguous, a.flags.f_contiguous) == (b.flags.c_contiguous, b.flags.f_contiguous)
    rs, rf = stock.raw.robots[0], fast.raw.robots[0]
    assert np.array_equal(rs.torques, rf.torques) and np.array_equal(
        rs.gripper.current_action, rf.gripper.current_action
    )
    for name in ROBOT_BUFFERS:
        assert np.array_equal(getattr(rs, name).current, getattr(rf, name).current), f"{where}: robot.{name} differs"
    clocks = [
        [(o._time_since_last_sample, o._sampled, o._current_delay) for o in env.raw._observables.values()]
        for env in (stock, fast)
    ]
    assert clocks[0] == clocks[1], f"{where}: observable sampling clocks differ"


def test_random_actions_are_bit_identical(pair):
    stock, fast = pair
    rng = np.random.default_rng(123)
    for init_state in (1, 7):
        outs = [_reset(env, init_state, seed=init_state) for env in pair]
        _assert_same(stock, fast, outs[0], outs[1], f"reset {init_state}")
        for step in range(RANDOM_STEPS // 2):
            action = rng.uniform(-1.5, 1.5, size=7)
            outs = [env.step(action) for env in pair]
            _assert_same(stock, fast, outs[0], outs[1], f"init {init_state} step {step}")


@pytest.mark.parametrize("noise", [0.0, 0.02])
def test_scripted_expert_episode_is_bit_identical(pair, noise):
    stock, fast = pair
    init_state, seed = (0, 5) if noise == 0.0 else (3, 11)
    queues = []
    for env in pair:
        source = ScriptedBackend(noise=noise)
        source.reset(f"{env.task.task_id}/{init_state}/{seed}", env.task.task_id, seed)
        queues.append(ActionQueue(source))
    outs = [_reset(env, init_state, seed) for env in pair]
    _assert_same(stock, fast, outs[0], outs[1], "reset")
    successes = 0
    for step in range(EXPERT_STEPS if noise == 0.0 else NOISY_EXPERT_STEPS):
        actions = [queue.next(out[0]) for queue, out in zip(queues, outs, strict=True)]
        assert np.array_equal(actions[0], actions[1]), f"step {step}: the experts chose different actions"
        outs = [env.step(action) for env, action in zip(pair, actions, strict=True)]
        _assert_same(stock, fast, outs[0], outs[1], f"expert step {step}")
        successes += outs[0][4]["success"]
        if outs[0][2] or outs[0][3]:
            break
    if noise == 0.0:  # the noise-free expert solves both tasks: a success flag turning True was compared
        assert successes == 1


def test_apply_is_idempotent_and_reversible(pair):
    _, fast = pair
    raw = fast.raw
    assert speedups.apply(raw) and speedups.is_applied(raw)
    speedups.remove(raw)
    assert "step" not in vars(raw) and not speedups.is_applied(raw)  # the class's stock step again
    assert speedups.apply(raw) and speedups.is_applied(raw)


@pytest.mark.parametrize("speed", [3e9, 1e11])
def test_a_diverged_state_is_stepped_as_stock_steps_it(pair, speed, tmp_path, monkeypatch):
    """A huge joint speed (1e11: MuJoCo resets the data mid-step) takes the stock sequence."""
    monkeypatch.chdir(tmp_path)  # MuJoCo writes its warnings to MUJOCO_LOG.TXT in the working directory
    stock, fast = pair
    for env in pair:
        _reset(env, 2, seed=2)
        env.raw.sim.data.qvel[0] = speed
    action = np.array([0.3, -0.2, 0.1, 0, 0, 0.1, 1.0])
    for step in range(2):
        outs = [env.step(action) for env in pair]
        _assert_same(stock, fast, outs[0], outs[1], f"diverged step {step}")

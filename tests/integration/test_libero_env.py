"""The LIBERO environment wrapper on a real simulation (libero_spatial task 0)."""

import numpy as np
import pytest

from agentic_exec.suites import TaskSelectionError
from sim_worker.env import LiberoEnv, LiberoEnvConfig

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def env():
    env = LiberoEnv(LiberoEnvConfig("libero_spatial", 0, max_steps=40))
    yield env
    env.close()


def test_reset_restores_the_fixed_initial_state(env):
    first, _ = env.reset(options={"init_state": 3})
    for _ in range(10):
        env.step(np.array([1, 0, 0, 0, 0, 0, -1.0]))
    again, info = env.reset(options={"init_state": 3})
    other, _ = env.reset(options={"init_state": 4})
    # Nothing of the steps in between survives the soft reset (sim_worker/soft_reset.py).
    assert np.array_equal(first.state, again.state)
    assert not np.allclose(first.state[:3], other.state[:3], atol=1e-4)
    assert again.step == 0 and again.task_id == "libero_spatial/0" and not info["success"]
    assert env.timings["reset_s"] < 1.0  # soft reset; a hard reset takes seconds


def test_state_layout_and_no_images_by_default(env):
    obs, _ = env.reset(options={"init_state": 0, "episode_id": "ep-x"})
    assert obs.state.shape == (16,) and obs.state.dtype == np.float32
    assert obs.images == {} and obs.privileged == {}
    assert obs.episode_id == "ep-x" and "black bowl" in obs.instruction
    assert abs(np.linalg.norm(obs.part("eef_quat_xyzw")) - 1) < 1e-3
    assert 0.0 <= obs.part("gripper_qpos")[0] <= 0.05


def test_contact_flag_is_off_in_free_space_and_on_when_pushing_into_the_table(env):
    env.reset(options={"init_state": 0})
    flags, forces = [], []
    for _ in range(35):  # straight down at full speed, then against the table
        _, _, _, _, info = env.step(np.array([0, 0, -1, 0, 0, 0, -1.0]))
        flags.append(info["contact"])
        forces.append(info["contact_force"])
    assert not any(flags[:5]) and max(forces[:5]) < 5.0  # resting bias removed
    assert flags[-1] and forces[-1] > 20.0


def test_truncation_at_the_step_budget_is_a_failure(env):
    env.reset(options={"init_state": 0})
    for step in range(1, 41):
        _, reward, terminated, truncated, info = env.step(np.zeros(7))
        if step < 40:
            assert not truncated
    assert truncated and not terminated and reward == 0.0 and not info["success"]


def test_success_is_reported_when_the_goal_holds(env):
    """Put the bowl on the plate by hand: the next step must report success and terminate."""
    env.reset(options={"init_state": 0})
    raw = env.raw
    sim = raw.sim
    bowl = raw.objects_dict["akita_black_bowl_1"]
    plate_body = sim.model.body_name2id(raw.objects_dict["plate_1"].root_body)
    address = sim.model.jnt_qposadr[sim.model.joint_name2id(bowl.joints[0])]
    qpos = sim.data.qpos.copy()
    qpos[address : address + 3] = sim.data.body_xpos[plate_body] + np.array([0, 0, 0.03])
    sim.data.qpos[:] = qpos
    sim.forward()
    for _ in range(15):  # let it come to rest on the plate
        _, reward, terminated, _, info = env.step(np.array([0, 0, 0, 0, 0, 0, -1.0]))
        if terminated:
            break
    assert terminated and info["success"] and reward == 1.0


def test_bad_selection_is_refused(env):
    with pytest.raises(TaskSelectionError, match="initial states 0-49"):
        env.reset(options={"init_state": 50})
    with pytest.raises(TaskSelectionError, match="tasks 0-9"):
        LiberoEnv(LiberoEnvConfig("libero_spatial", 10))
    with pytest.raises(ValueError, match="unknown cameras"):
        LiberoEnvConfig("libero_spatial", 0, cameras={"top": (128, 128)})
    with pytest.raises(ValueError, match="7 finite"):
        env.step(np.zeros(6))


def test_placement_jitter_shifts_the_movable_objects_from_the_episode_seed(env):
    from sim_worker.privileged import privileged_state

    def positions(**options) -> dict[str, np.ndarray]:
        env.reset(seed=options.pop("seed", None), options={"init_state": 2, **options})
        state = privileged_state(env.raw)
        return {name: state[f"{name}/pos"].copy() for name in env.raw.objects_dict}

    plain, again = positions(), positions()
    shifted = positions(placement_jitter=0.03, seed=5)
    assert all(np.array_equal(plain[n], again[n]) for n in plain)  # no jitter: the initial state as it was
    assert positions(placement_jitter=0.03, seed=5).keys() == shifted.keys()
    assert all(np.array_equal(shifted[n], v) for n, v in positions(placement_jitter=0.03, seed=5).items())
    other = positions(placement_jitter=0.03, seed=6)
    moved = {n: float(np.linalg.norm(shifted[n][:2] - plain[n][:2])) for n in plain}
    assert max(moved.values()) > 0.005, moved
    assert max(moved.values()) < 0.12, moved  # within the 2-sigma clip per axis, plus settling
    assert any(not np.allclose(shifted[n], other[n]) for n in plain)  # another seed, other shifts

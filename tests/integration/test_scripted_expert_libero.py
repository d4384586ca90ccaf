"""The scripted expert on real LIBERO episodes, in process (no gRPC).

Slow: builds a LIBERO env (~6 s) and runs up to one full episode (~2-5 s on a CPU).
"""

from __future__ import annotations

import os

import numpy as np
import pytest

from agentic_exec.observation import Observation
from services.action_server.backend import BackendError
from services.backends.scripted.backend import ScriptedBackend

pytestmark = pytest.mark.slow

libero = pytest.importorskip("libero.libero")

SPATIAL_BUDGET = 220
SETTLE_ACTION = [0.0] * 6 + [-1.0]


def _make_env(suite_name: str, task_index: int):
    from libero.libero import benchmark, get_libero_path
    from libero.libero.envs import OffScreenRenderEnv

    suite = benchmark.get_benchmark_dict()[suite_name]()
    task = suite.get_task(task_index)
    path = os.path.join(get_libero_path("bddl_files"), task.problem_folder, task.bddl_file)
    env = OffScreenRenderEnv(bddl_file_name=path, use_camera_obs=False, has_offscreen_renderer=False, hard_reset=False)
    return env, suite.get_task_init_states(task_index)


def _observation(obs: dict, env, task_id: str, step: int) -> Observation:
    from sim_worker.privileged import privileged_state

    state = np.concatenate(
        [obs["robot0_eef_pos"], obs["robot0_eef_quat"], obs["robot0_gripper_qpos"], obs["robot0_joint_pos"]]
    ).astype(np.float32)
    return Observation(state=state, task_id=task_id, episode_id="it", step=step, privileged=privileged_state(env.env))


@pytest.fixture(scope="module")
def spatial_env():
    env, init_states = _make_env("libero_spatial", 0)
    yield env, init_states
    env.close()


def test_privileged_state_is_documented_float32_and_cheap(spatial_env):
    import time

    from sim_worker.privileged import privileged_state

    env, init_states = spatial_env
    env.reset()
    env.set_init_state(init_states[0])
    raw = env.env
    state = privileged_state(raw)
    for name in ("akita_black_bowl_1", "plate_1", "wooden_cabinet_1", "flat_stove_1"):
        assert state[f"{name}/pos"].shape == (3,) and state[f"{name}/quat"].shape == (4,)
        assert state[f"{name}/bbox"].shape == (6,)
    assert state["main_table_plate_region/size"].shape == (3,)
    assert "wooden_cabinet_1/joints" in state  # the drawers' slides
    assert all(value.dtype == np.float32 for value in state.values())
    bowl = raw.sim.data.body_xpos[raw.obj_body_id["akita_black_bowl_1"]]
    assert np.allclose(state["akita_black_bowl_1/pos"], bowl, atol=1e-6)
    start = time.perf_counter()
    for _ in range(200):
        privileged_state(raw)
    assert (time.perf_counter() - start) / 200 < 0.001  # budget 0.2 ms; generous for loaded CI machines


def test_noise_free_expert_solves_libero_spatial_task_0(spatial_env):
    env, init_states = spatial_env
    backend = ScriptedBackend(noise=0.0)
    task_id = "libero_spatial/0"
    env.reset()
    obs = env.set_init_state(init_states[0])
    for _ in range(10):
        obs, *_ = env.step(SETTLE_ACTION)
    backend.reset("it", task_id, seed=0)
    success = False
    for step in range(SPATIAL_BUDGET):
        action = backend.infer(_observation(obs, env, task_id, step))
        assert action.shape == (1, 7) and np.all(np.abs(action) <= 1.0)
        obs, _, _, _ = env.step(action[0].tolist())
        if env.check_success():
            success = True
            break
    assert success, f"not solved in {SPATIAL_BUDGET} steps; last phase {backend.debug_state('it')['phase']}"


def test_unsupported_goal_is_refused_before_the_episode():
    backend = ScriptedBackend()
    with pytest.raises(BackendError, match=r"Turnon\(flat_stove_1\).*supports"):
        backend.reset("it", "libero_goal/7")  # "turn on the stove"

"""The scripted expert on real LIBERO episodes, in process (no gRPC).

Slow: builds a LIBERO env (~5 s) and runs one full episode (~2-5 s on a CPU).
"""

from __future__ import annotations

import numpy as np
import pytest

from services.action_server.backend import BackendError
from services.backends.scripted.backend import ScriptedBackend
from sim_worker.disturbance import DisturbanceConfig
from sim_worker.env import LiberoEnv, LiberoEnvConfig
from sim_worker.episode import EpisodeSpec, run_episode
from sim_worker.privileged import privileged_state

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def spatial_env():
    env = LiberoEnv(LiberoEnvConfig("libero_spatial", 0, privileged=True))
    yield env
    env.close()


def test_privileged_state_is_documented_float32_and_matches_the_simulator(spatial_env):
    obs, _ = spatial_env.reset(options={"init_state": 0})
    state = obs.privileged
    for name in ("akita_black_bowl_1", "plate_1", "wooden_cabinet_1", "flat_stove_1"):
        assert state[f"{name}/pos"].shape == (3,) and state[f"{name}/quat"].shape == (4,)
        assert state[f"{name}/bbox"].shape == (6,)
    assert state["main_table_plate_region/size"].shape == (3,)
    assert "wooden_cabinet_1/joints" in state  # the drawers' slides
    for key in ("joint_axes", "joint_anchors"):
        assert state[f"wooden_cabinet_1/{key}"].shape == (3, 3)
    for key in ("joint_handles", "joint_parts"):
        assert state[f"wooden_cabinet_1/{key}"].shape == (3, 6)
    assert state["flat_stove_1/joint_hinge"].tolist() == [1.0]
    assert state["wooden_cabinet_1_middle_region/joint_index"].tolist() == [1.0]
    assert all(value.dtype == np.float32 for value in state.values())
    raw = spatial_env.raw
    bowl = raw.sim.data.body_xpos[raw.obj_body_id["akita_black_bowl_1"]]
    assert np.allclose(state["akita_black_bowl_1/pos"], bowl, atol=1e-6)
    assert privileged_state(raw).keys() == state.keys()


def test_noise_free_expert_solves_libero_spatial_task_0(spatial_env):
    source = ScriptedBackend(noise=0.0)
    record = run_episode(spatial_env, source, EpisodeSpec("libero_spatial", 0, 0, seed=0), DisturbanceConfig())
    assert record.success and record.end_reason == "success" and record.steps < 220
    assert np.all(np.abs(record.policy_actions) <= 1.0)


def test_unknown_task_is_refused_before_the_episode():
    backend = ScriptedBackend()
    with pytest.raises(BackendError, match="libero_10 has tasks 0-9; got 12"):
        backend.reset("it", "libero_10/12")

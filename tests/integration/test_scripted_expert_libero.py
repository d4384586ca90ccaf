"""The scripted expert on real LIBERO episodes, in process (no gRPC).

Slow: builds a LIBERO env (~5 s) and runs one full episode (~2-5 s on a CPU).
"""

from __future__ import annotations

import numpy as np
import pytest

from agentic_exec.observation import observation_from_proto, observation_to_proto
from agentic_exec.privileged import PackedPrivileged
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
    xyzw = raw.sim.data.body_xquat[raw.obj_body_id["akita_black_bowl_1"]][[1, 2, 3, 0]]
    assert np.allclose(state["akita_black_bowl_1/quat"], xyzw, atol=1e-6)


def test_privileged_state_is_packed_fresh_every_step_and_travels_as_that_vector(spatial_env):
    first, _ = spatial_env.reset(options={"init_state": 0})
    packed = first.privileged
    assert isinstance(packed, PackedPrivileged) and packed.flat.dtype == np.float32
    before = packed.flat.copy()
    second, *_ = spatial_env.step(np.array([0.5, 0, 0, 0, 0, 0, -1.0]))
    np.testing.assert_array_equal(packed.flat, before)  # the next step did not write into it
    assert second.privileged.layout is packed.layout and not np.array_equal(second.privileged.flat, before)
    wire = observation_to_proto(second)
    assert wire.privileged_packed.data == second.privileged.flat.tobytes()
    back = observation_from_proto(wire).privileged
    assert list(back) == list(second.privileged)
    for key in second.privileged:
        np.testing.assert_array_equal(back[key], second.privileged[key])


def test_noise_free_expert_solves_libero_spatial_task_0(spatial_env):
    source = ScriptedBackend(noise=0.0)
    record = run_episode(spatial_env, source, EpisodeSpec("libero_spatial", 0, 0, seed=0), DisturbanceConfig())
    assert record.success and record.end_reason == "success" and record.steps < 220
    assert np.all(np.abs(record.policy_actions) <= 1.0)


def test_unknown_task_is_refused_before_the_episode():
    backend = ScriptedBackend()
    with pytest.raises(BackendError, match="libero_10 has tasks 0-9; got 12"):
        backend.reset("it", "libero_10/12")

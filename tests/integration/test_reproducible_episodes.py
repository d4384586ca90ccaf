"""An episode is a function of (task, initial state, seeds) alone: run first in a fresh env or after
other episodes (with pushes and rollbacks of their own), it gives the same trajectory bit for bit.

Slow: two LIBERO envs and six supervised episodes of libero_spatial 0 (about a minute on a CPU).
"""

from __future__ import annotations

import numpy as np
import pytest

from services.backends.scripted.backend import ScriptedBackend
from services.supervisor.server import SupervisorSettings, start_supervisor
from sim_worker.disturbance import DisturbanceConfig
from sim_worker.env import LiberoEnv, LiberoEnvConfig
from sim_worker.episode import EpisodeRecord, EpisodeSpec, episode_seed, run_episode
from sim_worker.supervision import SupervisorLink

pytestmark = pytest.mark.slow

SUITE, TASK = "libero_spatial", 0
PUSH = DisturbanceConfig(enabled=True)
NO_PUSH = DisturbanceConfig()
ARRAYS = ("actions", "policy_actions", "proprio", "contact", "contact_force", "recovery", "sim_states")


def spec(init_state: int) -> EpisodeSpec:
    return EpisodeSpec(SUITE, TASK, init_state, episode_seed(0, SUITE, TASK, init_state))


@pytest.fixture(scope="module")
def oracle():
    """The oracle supervisor over the expert without self-recovery: pushes and rollbacks (RETRY and
    REPAIR) in the same episodes."""
    server = start_supervisor(SupervisorSettings(port=0, rest_port=None, policy="oracle"))
    link = SupervisorLink(f"127.0.0.1:{server.port}")
    yield link
    link.close()
    server.stop(0)


def run(env: LiberoEnv, link: SupervisorLink, episode: EpisodeSpec, disturbance: DisturbanceConfig) -> EpisodeRecord:
    return run_episode(env, ScriptedBackend(recover=False), episode, disturbance, supervisor=link, record=True)


def test_an_episode_is_bit_identical_fresh_and_after_three_other_episodes(oracle):
    target = spec(6)  # pushed at step 76, then a RETRY (found by running the oracle on 0-7)
    fresh_env = LiberoEnv(LiberoEnvConfig(SUITE, TASK, privileged=True))
    try:
        fresh = run(fresh_env, oracle, target, PUSH)
    finally:
        fresh_env.close()
    assert [d["mode"] for d in fresh.decisions], "the target episode should carry a rollback"

    used_env = LiberoEnv(LiberoEnvConfig(SUITE, TASK, privileged=True))
    try:
        before = [run(used_env, oracle, spec(1), NO_PUSH), run(used_env, oracle, spec(4), PUSH)]
        before.append(run(used_env, oracle, spec(3), PUSH))
        # Whatever else in the process draws from numpy's global stream must not matter either.
        np.random.seed(12345)
        np.random.uniform(size=17)
        again = run(used_env, oracle, target, PUSH)
    finally:
        used_env.close()
    assert {d["mode"] for r in before for d in r.decisions} >= {"RETRY", "REPAIR"}

    assert (again.success, again.steps, again.disturbed_at, again.end_reason) == (
        fresh.success,
        fresh.steps,
        fresh.disturbed_at,
        fresh.end_reason,
    )
    assert again.decisions == fresh.decisions
    for name in ARRAYS:
        a, b = getattr(fresh, name), getattr(again, name)
        assert a.shape == b.shape, name
        differing = np.flatnonzero(~np.all((a == b).reshape(len(a), -1), axis=1))
        assert differing.size == 0, f"{name} first differs at step {differing[0]}"
    for key, values in fresh.observations.items():
        assert np.array_equal(values, again.observations[key]), key


def test_the_soft_reset_leaves_nothing_of_the_last_episode_in_the_simulation():
    """Right after a reset, every mjData array and the model's body poses (fixtures are placed
    there, not in qpos) equal a fresh env's, and so do the robot's gripper command and torques."""
    fresh = LiberoEnv(LiberoEnvConfig(SUITE, TASK))
    used = LiberoEnv(LiberoEnvConfig(SUITE, TASK))
    try:
        rng = np.random.default_rng(0)
        for init_state in (3, 7):
            used.reset(options={"init_state": init_state})
            for _ in range(40):
                used.step(rng.uniform(-1, 1, 7))
        fresh.reset(options={"init_state": 1})
        used.reset(options={"init_state": 1})
        a, b = fresh.raw.sim, used.raw.sim
        assert np.array_equal(a.model.body_pos, b.model.body_pos)
        assert np.array_equal(a.model.body_quat, b.model.body_quat)
        nefc = a.data._data.nefc
        assert nefc == b.data._data.nefc
        for name in ("qpos", "qvel", "act", "ctrl", "qacc_warmstart", "qacc", "xpos", "sensordata", "efc_force"):
            x, y = getattr(a.data._data, name), getattr(b.data._data, name)
            if name.startswith("efc"):
                x, y = x[:nefc], y[:nefc]
            assert np.array_equal(x, y), name
        ra, rb = fresh.raw.robots[0], used.raw.robots[0]
        assert np.array_equal(ra.gripper.current_action, rb.gripper.current_action)
        assert np.array_equal(ra.controller.goal_pos, rb.controller.goal_pos)
    finally:
        fresh.close()
        used.close()

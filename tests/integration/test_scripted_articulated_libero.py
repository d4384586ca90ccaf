"""The scripted expert's articulated-object primitives on real LIBERO episodes, in process.

Slow: each test builds one LIBERO env (~3-5 s) and runs one noise-free episode (~3-10 s on a
CPU): a pull (open the middle drawer), a push (close the drawer a bowl went into), a knob
turn (turn on the stove) and two placements on one region (both moka pots on the stove).
"""

from __future__ import annotations

import pytest

from services.backends.scripted.backend import ScriptedBackend
from sim_worker.disturbance import DisturbanceConfig
from sim_worker.env import LiberoEnv, LiberoEnvConfig
from sim_worker.episode import EpisodeSpec, run_episode

pytestmark = pytest.mark.slow


def _episode(suite: str, task: int, init_state: int):
    env = LiberoEnv(LiberoEnvConfig(suite, task, privileged=True))
    try:
        source = ScriptedBackend(noise=0.0)
        spec = EpisodeSpec(suite, task, init_state, seed=0)
        return run_episode(env, source, spec, DisturbanceConfig())
    finally:
        env.close()


def test_pull_opens_the_middle_drawer():
    record = _episode("libero_goal", 0, 0)  # "open the middle drawer of the cabinet"
    assert record.success and record.steps < 200


def test_turn_switches_the_stove_on():
    record = _episode("libero_goal", 7, 0)  # "turn on the stove"
    assert record.success and record.steps < 150


def test_push_closes_the_drawer_after_the_bowl_went_in():
    record = _episode("libero_10", 3, 0)  # "put the black bowl in the bottom drawer of the cabinet and close it"
    assert record.success and record.steps < 350


def test_two_moka_pots_go_side_by_side_on_the_stove():
    record = _episode("libero_10", 8, 1)  # "put both moka pots on the stove" (the stove is already on)
    assert record.success and record.steps < 400

"""A soft reset that leaves nothing of the episodes before it behind.

LIBERO's soft reset (`hard_reset=False`, then `set_init_state`) restores qpos and qvel from the
benchmark's initial state and resets MuJoCo's data (`mj_resetData`: warm start, ctrl, act, time
and every derived quantity), but two things survive it, measured by comparing every mjData array,
every model array and the Python attributes of the env, its robots, controllers and grippers
between a fresh env and one that ran other episodes (`tests/integration/test_reproducible_episodes.py`):

1. **Fixture placement.** `BDDLBaseDomain._reset_internal` re-samples the placement of every
   object from the global `np.random` stream; movable objects are then overwritten by the
   initial state's qpos, but fixtures (cabinets, stoves, ...) are static bodies whose placement
   is written into `model.body_pos`/`body_quat` and is in no saved state. Their pose therefore
   depended on how much of the global stream earlier episodes (and anything else in the process)
   had used: up to 1.3 cm and 0.016 in quaternion apart on libero_spatial 0. We draw the samplers
   from a global stream seeded by (task, initial state) and put the caller's stream back after,
   so a fixture's pose is a function of the initial state alone and no one else's randomness moves.
2. **The gripper's command.** `PandaGripper.format_action` integrates its command in
   `current_action`, which only a hard reset (a new gripper model) clears; the first grip of an
   episode started from the last episode's command. The robot's last `torques` survive too.
   Both are put back to what a freshly built robot holds.

Nothing here changes the soft reset's cost beyond a seed and two assignments.
"""

from __future__ import annotations

import zlib
from collections.abc import Iterator
from contextlib import contextmanager

import numpy as np


def placement_seed(task_id: str, init_state: int) -> int:
    """The seed of the placement samplers for one task's initial state."""
    return zlib.crc32(f"{task_id}/placement/{init_state}".encode())


@contextmanager
def seeded_global_numpy(seed: int) -> Iterator[None]:
    """Run the block on numpy's global stream seeded with `seed`, then restore the caller's stream
    (robosuite's and LIBERO's samplers draw from the global stream and take no generator)."""
    saved = np.random.get_state()
    np.random.seed(seed)
    try:
        yield
    finally:
        np.random.set_state(saved)


def clear_robot_state(raw_env) -> None:
    """Put back what robosuite's soft reset leaves of the last episode in each robot."""
    for robot in raw_env.robots:
        gripper = getattr(robot, "gripper", None)
        if gripper is not None and hasattr(gripper, "current_action"):
            gripper.current_action = np.zeros(gripper.dof)
        robot.torques = None


def soft_reset(control_env, task_id: str, init_state_index: int, init_state: np.ndarray) -> dict:
    """Reset `control_env` (LIBERO's `ControlEnv`) to one initial state, exactly as a freshly built
    env would be after the same reset; returns the raw observation."""
    with seeded_global_numpy(placement_seed(task_id, init_state_index)):
        control_env.reset()
    clear_robot_state(control_env.env)
    return control_env.set_init_state(init_state)

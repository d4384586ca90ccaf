"""Shifted object placements: demonstrations that start from more varied initial states than the
benchmark's 50 (`record-demos --placement-jitter`).

After the benchmark's initial state is restored, every movable object (LIBERO's `objects_dict`:
what the robot may pick up or push, not the fixtures) is moved in the table plane by a shift
drawn from N(0, sigma) per axis, clipped at 2 sigma, before the env's settle steps let it come to
rest. Its height and orientation are kept. The scripted expert plans from the poses it finds, so
it demonstrates the task from placements the fixed initial states never show, such as the
target object a few centimetres from where a push left it.
"""

from __future__ import annotations

import mujoco
import numpy as np


def shift_objects(raw_env, rng: np.random.Generator, sigma: float) -> dict[str, np.ndarray]:
    """Shift the free-jointed movable objects of `raw_env` (the raw `BDDLBaseDomain`) in x and y;
    returns object name -> the shift applied [2], in metres."""
    model, data = raw_env.sim.model._model, raw_env.sim.data._data
    shifts = {}
    for name in raw_env.objects_dict:
        for joint in getattr(raw_env.get_object(name), "joints", None) or []:
            joint_id = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, joint)
            if joint_id < 0 or model.jnt_type[joint_id] != mujoco.mjtJoint.mjJNT_FREE:
                continue
            shift = np.clip(rng.normal(0.0, sigma, size=2), -2 * sigma, 2 * sigma)
            address = model.jnt_qposadr[joint_id]
            data.qpos[address : address + 2] += shift
            data.qvel[model.jnt_dofadr[joint_id] : model.jnt_dofadr[joint_id] + 6] = 0.0
            shifts[name] = shift
    mujoco.mj_forward(model, data)
    return shifts

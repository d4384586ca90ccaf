"""State and action conventions of the original LIBERO evaluators, as pure functions.

Our proprioceptive state is `agentic_exec.contract.STATE_LAYOUT` (eef_pos 3, eef_quat_xyzw 4,
gripper_qpos 2, joint_pos 7). openpi's and LeRobot's LIBERO policies were trained on an 8-D
state instead: eef position, the axis-angle of the eef quaternion (robosuite's
`quat2axisangle`, as openpi's `examples/libero/main.py` copies it), and the two gripper finger
positions. OpenVLA sees no state.

Gripper commands: LIBERO takes -1 = open, +1 = close. openpi and LeRobot LIBERO policies emit
that already. OpenVLA emits [0, 1] with 1 = open (its data loader flipped the sign), so its
evaluator maps [0, 1] -> [-1, +1], binarises with `np.sign` and then inverts
(`normalize_gripper_action(binarize=True)` then `invert_gripper_action`).
"""

from __future__ import annotations

import numpy as np

from agentic_exec.contract import STATE, STATE_DIM
from agentic_exec.rotations import quat2axisangle

#: The 8-D LIBERO state of openpi and LeRobot: eef_pos 3, eef axis-angle 3, gripper_qpos 2.
LIBERO_STATE_DIM = 8


def libero_state(state: np.ndarray) -> np.ndarray:
    """Our STATE_LAYOUT vector -> the 8-D [eef_pos, axis-angle, gripper_qpos] state (float32)."""
    state = np.asarray(state)
    if state.shape != (STATE_DIM,):
        raise ValueError(f"state must have {STATE_DIM} entries (STATE_LAYOUT), got shape {state.shape}")
    return np.concatenate(
        [state[STATE["eef_pos"]], quat2axisangle(state[STATE["eef_quat_xyzw"]]), state[STATE["gripper_qpos"]]]
    ).astype(np.float32)


def normalize_gripper_action(action: np.ndarray, binarize: bool = True) -> np.ndarray:
    """OpenVLA's `robot_utils.normalize_gripper_action`: last entry [0, 1] -> [-1, +1], then
    `np.sign` when binarising (so exactly 0.5 maps to 0). Returns a new array."""
    action = np.array(action, dtype=np.float64)
    action[..., -1] = 2.0 * (action[..., -1] - 0.0) / (1.0 - 0.0) - 1.0
    if binarize:
        action[..., -1] = np.sign(action[..., -1])
    return action


def invert_gripper_action(action: np.ndarray) -> np.ndarray:
    """OpenVLA's `robot_utils.invert_gripper_action`: flip the sign of the last entry. Returns a new array."""
    action = np.array(action, dtype=np.float64)
    action[..., -1] = action[..., -1] * -1.0
    return action


def openvla_to_libero(action: np.ndarray) -> np.ndarray:
    """An OpenVLA action (gripper in [0, 1], 1 = open) as LIBERO executes it (-1 open, +1 close)."""
    return invert_gripper_action(normalize_gripper_action(action, binarize=True))


def libero_to_openvla_gripper(gripper: float) -> float:
    """The OpenVLA gripper output that `openvla_to_libero` maps to LIBERO's `gripper` (-1 or +1);
    for fake servers that replay LIBERO actions."""
    return (1.0 - float(np.sign(gripper))) / 2.0

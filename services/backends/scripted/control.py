"""From a Decision to a LIBERO OSC_POSE action.

The action is a delta in [-1, 1]^7: translation (x 0.05 m per step), rotation as a world
axis-angle (x 0.5 rad per step), gripper -1 open / +1 close. A proportional law on the
remaining error, clipped to the phase's speed limit, is enough because the OSC controller
tracks the commanded delta closely at 20 Hz.
"""

from __future__ import annotations

import numpy as np

from agentic_exec.rotations import axis_angle_rotation, rotation_vector, yaw_rotation

from .phases import Decision, Percept

#: Action per metre of position error (saturates at 1 beyond 6.7 cm).
POSITION_GAIN = 15.0
#: Action per radian of orientation error.
ROTATION_GAIN = 1.6
#: The home orientation: gripper pointing down, fingers closing along world y.
DOWN = np.diag([1.0, -1.0, -1.0])
#: Panda joint 7 (the wrist) turns within +-2.897 rad; keep a margin.
WRIST_LIMIT = 2.7


def nearest_symmetric_yaw(target: float, current: float, wrist: float | None = None) -> float:
    """Of target and target +- pi (the gripper is symmetric), the one nearest `current`
    that the wrist joint can reach.

    With the gripper pointing down, turning the hand by d about world z turns joint 7 by
    about -d, so a candidate is reachable when |wrist - d| stays within WRIST_LIMIT.
    """
    candidates = [current + _wrap(target + k * np.pi - current) for k in (0, 1)]
    if wrist is not None:
        reachable = [c for c in candidates if abs(wrist - (c - current)) <= WRIST_LIMIT]
        candidates = reachable or candidates
    return min(candidates, key=lambda c: abs(c - current))


def action_for(decision: Decision, percept: Percept) -> np.ndarray:
    """The float32[7] OSC_POSE action that moves towards the decision's target."""
    action = np.zeros(7, dtype=np.float32)
    translation = (decision.target - percept.eef_pos) * POSITION_GAIN
    norm = float(np.linalg.norm(translation))
    if norm > decision.speed > 0:
        translation *= decision.speed / norm
    elif decision.speed == 0:
        translation[:] = 0.0
    action[:3] = np.clip(translation, -1.0, 1.0)

    yaw = percept.yaw if decision.yaw is None else nearest_symmetric_yaw(decision.yaw, percept.yaw, percept.wrist)
    desired = yaw_rotation(yaw) @ DOWN
    if decision.tilt is not None:
        desired = axis_angle_rotation(decision.tilt) @ desired
    error = rotation_vector(desired @ percept.eef_rot.T)
    action[3:6] = np.clip(error * ROTATION_GAIN, -1.0, 1.0)
    action[6] = decision.gripper
    return action


def _wrap(angle: float) -> float:
    return float((angle + np.pi) % (2 * np.pi) - np.pi)

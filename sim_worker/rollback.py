"""The rollback servo: drives the end-effector to a RETRY/REPAIR target with OSC_POSE deltas.

Translation error x gain / 0.05 m, rotation error (world-frame axis-angle of R_target R_current^T,
as robosuite's OSC applies deltas) x gain / 0.5 rad, each scaled down as a vector (direction
kept) to its limit; gripper -1 (open). With a joint posture to return to, the worker makes it the
controller's null-space target for the rollback (`LiberoEnv.hold_posture`): the servo's commands
fix the end-effector pose, the null space the rest of the arm, and the rollback is reached only
when every joint is within `joint_tol` too. A rollback ends when `reached` or after `max_steps`. Its
steps are not nominal: the episode loop marks them `recovery` so the supervisor keeps them out of
the execution history (docs/method.md, Recovery). Only the simulation worker runs this.
"""

from __future__ import annotations

import numpy as np

from agentic_exec.config import Config
from agentic_exec.contract import Pose
from agentic_exec.rotations import rotation_error


class RollbackConfig(Config):
    """The rollback servo: gains, limits, tolerances, step budget."""

    pos_tol: float = 0.01
    """Position tolerance (m) for `reached`."""
    rot_tol: float = 0.1
    """Orientation tolerance (rad) for `reached`."""
    max_steps: int = 40
    """Step budget of one rollback (2 s at 20 Hz; the steps count toward the episode budget)."""
    position_gain: float = 0.8
    """Fraction of the remaining position error commanded per step (< 1: the OSC lags a little)."""
    rotation_gain: float = 0.8
    """Fraction of the remaining rotation error commanded per step."""
    max_translation: float = 0.8
    """Largest translation command component (0.8 x 5 cm = 4 cm per step)."""
    max_rotation: float = 1.0
    """Largest rotation command component (1.0 x 0.5 rad per step)."""
    action_scale: float = 0.05
    """Metres per unit of translational action (LIBERO OSC_POSE output_max)."""
    rotation_scale: float = 0.5
    """Radians per unit of rotational action."""
    gripper: float = -1.0
    """Gripper command during rollback (-1: open; the paper keeps it open)."""
    joint_tol: float = 0.05
    """Largest joint error (rad) for `reached` when the rollback returns a joint posture."""

    def check(self) -> list[str]:
        positive = ["pos_tol", "rot_tol", "joint_tol", "position_gain", "rotation_gain"]
        positive += ["action_scale", "rotation_scale"]
        problems = [f"{n}={getattr(self, n)} must be > 0" for n in positive if not getattr(self, n) > 0]
        if self.max_steps < 1:
            problems.append(f"max_steps={self.max_steps} must be >= 1")
        for n in ("max_translation", "max_rotation"):
            if not 0 < getattr(self, n) <= 1:
                problems.append(f"{n}={getattr(self, n)} must be in (0, 1]")
        if not -1 <= self.gripper <= 1:
            problems.append(f"gripper={self.gripper} must be in [-1, 1]")
        return problems


def _limit(vector: np.ndarray, limit: float) -> np.ndarray:
    """Scale `vector` down (direction kept) so that no component exceeds `limit`."""
    largest = float(np.max(np.abs(vector)))
    return vector * (limit / largest) if largest > limit else vector


def servo_action(pose: Pose, target: Pose, config: RollbackConfig) -> np.ndarray:
    """One OSC_POSE delta action float32[7] in [-1, 1] moving `pose` toward `target`."""
    action = np.empty(7, dtype=np.float32)
    translation = (target.pos - pose.pos) * (config.position_gain / config.action_scale)
    rotation = rotation_error(pose.quat, target.quat) * (config.rotation_gain / config.rotation_scale)
    action[:3] = _limit(translation, config.max_translation)
    action[3:6] = _limit(rotation, config.max_rotation)
    action[6] = config.gripper
    return action


def reached(pose: Pose, target: Pose, pos_tol: float, rot_tol: float) -> bool:
    """Whether `pose` is within pos_tol (m) and rot_tol (rad) of `target`."""
    if float(np.linalg.norm(target.pos - pose.pos)) > pos_tol:
        return False
    return float(np.linalg.norm(rotation_error(pose.quat, target.quat))) <= rot_tol


class Rollback:
    """One rollback in progress: `next_action(pose)` gives the next command, or None once the
    target is reached (`outcome == "reached"`) or the budget is spent (`outcome == "budget"`)."""

    def __init__(self, target: Pose, config: RollbackConfig | None = None, joints: np.ndarray | None = None):
        self.target, self.config = target, config or RollbackConfig()
        #: The joint posture to return to as well (float [7]); None: the pose only.
        self.joints = None if joints is None else np.asarray(joints, dtype=np.float64)
        self.steps = 0
        self.outcome: str | None = None

    def next_action(self, pose: Pose, joints: np.ndarray | None = None) -> np.ndarray | None:
        """`joints`: the arm's joint positions now, needed when the rollback returns a posture."""
        cfg = self.config
        if self.outcome is not None:
            return None
        if reached(pose, self.target, cfg.pos_tol, cfg.rot_tol) and self._posture_reached(joints):
            self.outcome = "reached"
            return None
        if self.steps >= cfg.max_steps:
            self.outcome = "budget"
            return None
        self.steps += 1
        return servo_action(pose, self.target, cfg)

    def _posture_reached(self, joints: np.ndarray | None) -> bool:
        if self.joints is None:
            return True
        if joints is None:
            raise ValueError("this rollback returns a joint posture: next_action needs the joint positions")
        return float(np.max(np.abs(np.asarray(joints) - self.joints))) <= self.config.joint_tol

"""End-effector contact flag from the wrist force sensor (docs/method.md#recovery).

The sensor reads the hand's own weight even in free space, and in the sensor frame that
reading turns with the wrist. We therefore rotate each reading into the world frame, where
the resting load is constant, and subtract the load measured while the robot settles.
The force is only thresholded; it is never a policy input.
"""

from __future__ import annotations

import numpy as np

DEFAULT_THRESHOLD_N = 5.0


class ContactSensor:
    """Bias-corrected end-effector force for one robosuite single-arm env."""

    def __init__(self, env, threshold_n: float = DEFAULT_THRESHOLD_N):
        if threshold_n <= 0:
            raise ValueError(f"contact threshold must be > 0 N, got {threshold_n}")
        self.threshold_n = threshold_n
        robot = env.robots[0]
        model = env.sim.model
        sensor_name = robot.gripper.important_sensors["force_ee"]
        sensor_id = model.sensor_name2id(sensor_name)
        self._data = env.sim.data
        self._start = int(np.sum(model.sensor_dim[:sensor_id]))
        self._site = int(model.sensor_objid[sensor_id])
        self._bias = np.zeros(3)
        self._samples: list[np.ndarray] = []

    def world_force(self) -> np.ndarray:
        """Raw sensor force rotated into the world frame, newtons."""
        local = np.asarray(self._data.sensordata[self._start : self._start + 3])
        rotation = np.asarray(self._data.site_xmat[self._site]).reshape(3, 3)
        return rotation @ local

    def begin_calibration(self) -> None:
        self._samples = []

    def sample_bias(self) -> None:
        """Record one free-space reading (call during the settle steps)."""
        self._samples.append(self.world_force())

    def end_calibration(self) -> None:
        # The last few settle steps are the quietest; the arm may still be swinging at first.
        if self._samples:
            self._bias = np.mean(self._samples[-5:], axis=0)

    def force(self) -> float:
        """Magnitude of the external force on the hand, resting bias removed, newtons."""
        return float(np.linalg.norm(self.world_force() - self._bias))

    def in_contact(self) -> tuple[bool, float]:
        force = self.force()
        return force >= self.threshold_n, force

"""The perception-noise model that makes the scripted expert fallible by design.

A visuomotor policy misjudges where to grasp and where to put things. The expert models
that with ONE setting, `noise` (metres, the standard deviation of its position estimates):

- grasp point: Gaussian offset N(0, noise^2) on x and y, N(0, (noise/2)^2) on z;
- grasp yaw: Gaussian offset N(0, (YAW_PER_METRE * noise)^2) radians;
- place point: Gaussian offset N(0, noise^2) on x and y of where the object is released.

The articulated-object primitives (`articulated.py`) read the same draw: the grasp-point
offset moves the handle, push point or knob they believe in, and the grasp-yaw offset turns
the joint's believed motion direction (pull, push) and the closing axis about z.

One draw is held for a whole attempt and redrawn only when the expert re-plans (its phase
regresses, e.g. a grasp slipped or a rollback put the robot back), so the error is a
consistent misjudgement, not per-step jitter a closed loop would average away. Draws come
from the episode's generator, seeded from `reset(..., seed)`, so episodes are reproducible.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

#: Yaw error per metre of position noise: 1 cm of noise -> about 3 degrees of yaw.
YAW_PER_METRE = 5.0


@dataclass(frozen=True)
class NoiseDraw:
    """One attempt's perception errors (all zero when noise is 0)."""

    grasp_offset: np.ndarray = field(default_factory=lambda: np.zeros(3))
    grasp_yaw: float = 0.0
    place_offset: np.ndarray = field(default_factory=lambda: np.zeros(2))


class PerceptionNoise:
    """Draws NoiseDraws of standard deviation `level` from a seeded generator."""

    def __init__(self, level: float, rng: np.random.Generator):
        if not np.isfinite(level) or level < 0:
            raise ValueError(f"noise must be a finite number >= 0, got {level!r}")
        self.level = float(level)
        self._rng = rng

    def draw(self) -> NoiseDraw:
        if self.level == 0.0:
            return NoiseDraw()
        sigma = self.level
        return NoiseDraw(
            grasp_offset=self._rng.normal(0.0, [sigma, sigma, sigma / 2]),
            grasp_yaw=float(self._rng.normal(0.0, YAW_PER_METRE * sigma)),
            place_offset=self._rng.normal(0.0, sigma, size=2),
        )

"""Action disturbances (docs/method.md, Evaluation): once per episode, at a uniformly random step, the
low-level action is replaced by noise U(-magnitude, magnitude) on every dimension for
`duration` consecutive steps. Seeded, so an episode's disturbance is reproducible.

`jitter` and `placement` are not part of any evaluation setting. `placement` shifts the objects at
the episode's start (`sim_worker.placement`); `jitter` adds Gaussian noise to the arm dimensions of
every executed action outside the push, for demonstrations in which the expert corrects its own small deviations
(`record-demos --jitter`, in the manner of DART: the labels stay the expert's commands).
"""

from __future__ import annotations

import numpy as np

from agentic_exec.config import Config


class DisturbanceConfig(Config):
    """Settings of the disturbance setting. Validated on construction."""

    enabled: bool = False
    duration: int = 5
    magnitude: float = 3.0
    #: Start step drawn uniformly from [window[0], window[1]] x step budget. The default covers
    #: the first half of the budget: the scripted expert and strong VLAs finish most successful
    #: episodes in about half of it, and a disturbance after the task is done tests nothing.
    window: tuple[float, float] = (0.0, 0.5)
    #: Fraction of episodes disturbed (drawn per episode from its seed): 1.0 is the disturbance
    #: setting; 0.5 a training mix of both settings.
    probability: float = 1.0
    #: Standard deviation of N(0, jitter) noise added to the 6 arm dimensions of every executed
    #: action outside the push (clipped to [-1, 1]); 0: none.
    jitter: float = 0.0
    #: Standard deviation, metres, of N(0, placement) shifts of every movable object in the table
    #: plane at the episode's start (`sim_worker.placement`, record-demos --placement-jitter); 0: the
    #: benchmark's initial state as it is.
    placement: float = 0.0

    def check(self) -> list[str]:
        problems = []
        if not 0.0 <= self.probability <= 1.0:
            problems.append(f"disturbance probability must be in [0, 1], got {self.probability}")
        lo, hi = self.window
        if not 0.0 <= lo <= hi <= 1.0:
            problems.append(f"disturbance window must satisfy 0 <= start <= end <= 1, got {self.window}")
        if self.duration <= 0 or self.magnitude <= 0:
            problems.append("disturbance duration and magnitude must be > 0")
        if not 0.0 <= self.placement <= 0.1:
            problems.append(f"placement jitter must be in [0, 0.1] m, got {self.placement}")
        if not 0.0 <= self.jitter <= 1.0:
            problems.append(f"jitter must be in [0, 1] (a standard deviation in action units), got {self.jitter}")
        return problems


class DisturbanceSchedule:
    """The disturbance of one episode: which steps, and the noise that replaces the action."""

    def __init__(self, cfg: DisturbanceConfig, budget: int, seed: int):
        self.cfg = cfg
        rng = np.random.default_rng(seed)
        last = max(0, budget - cfg.duration)  # the whole disturbance fits in the budget
        lo = min(int(round(cfg.window[0] * budget)), last)
        hi = max(lo, min(int(round(cfg.window[1] * budget)), last))
        self.start: int | None = int(rng.integers(lo, hi + 1)) if cfg.enabled else None
        # A separate stream, so the start step of a disturbed episode does not depend on probability.
        if (
            self.start is not None
            and cfg.probability < 1.0
            and np.random.default_rng([seed, 1]).random() >= cfg.probability
        ):
            self.start = None
        self._rng = rng
        self._jitter = np.random.default_rng([seed, 2]) if cfg.jitter > 0 else None

    def active(self, step: int) -> bool:
        return self.start is not None and self.start <= step < self.start + self.cfg.duration

    def apply(self, step: int, action: np.ndarray) -> tuple[np.ndarray, bool]:
        """The action to execute at `step`, and whether it was replaced by noise (the push; jitter
        does not count)."""
        if not self.active(step):
            if self._jitter is None:
                return action, False
            jittered = np.array(action, dtype=np.float32, copy=True)
            jittered[:6] += self._jitter.normal(0.0, self.cfg.jitter, size=6).astype(np.float32)
            return np.clip(jittered, -1.0, 1.0), False
        noise = self._rng.uniform(-self.cfg.magnitude, self.cfg.magnitude, size=np.shape(action))
        return noise.astype(np.float32), True

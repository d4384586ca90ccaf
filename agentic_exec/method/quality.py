"""Execution quality (paper §III-B, SPEC §1.1): local q_local from motion effectiveness and
smoothness, global q_global from the distance to successful reference trajectories.

One nominal step is the pair (pose reached after executing the action, the action). From an
`EpisodeRecord` that is `(proprio[t + 1], actions[t])` for t = 0..T-1. Recovery steps are never
fed in. The window holds the last W such pairs; p_k is the end-effector position of pair k.

Definitions (W positions p_{t-W+1..t}, W actions a_{t-W+1..t}, translation in metres = a[:3] x
action_scale):

- E = (||p_t - p_{t-W+1}|| / (W - 1)) / (mean_k ||a_k[:3]|| * action_scale + eps): the paper's E
  divided by the constant W - 1, so that perfect tracking of a steady command gives E = 1 (the
  fraction of commanded motion achieved). E_norm = E / (E + c) is unchanged by that constant once
  c is calibrated as the median reference E (both scale together).
- S = 1 / (1 + var(v) / (mean(v)^2 + eps_smoothness)) over the W - 1 speeds v_k = ||p_k - p_{k-1}||.
- q_local(t) = beta q_local(t-1) + (1 - beta) sigmoid(k (w1 E_norm + w2 S - b)).
- z_t = [mean eef pos (3), mean eef quat (4), mean gripper width (1), mean action (7), m, mean
  translation magnitude in metres] (17), z-scored with the library's statistics; d_t = mean distance
  to the k_nn nearest reference features of the current progress bin;
  q_global(t) = beta q_global(t-1) + (1 - beta) exp(-alpha d_t).
- q_agg = lambda q_local + (1 - lambda) q_global.

Warm-up: until W pairs have been seen the window is not full; E, S and d are undefined (NaN in
the sample, `ready=False`) and both scores hold their initial value 1.0. The first EMA update
happens on the W-th step. Reference features are likewise only taken from full windows.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

from agentic_exec.method.features import (
    FEATURE_DIM,
    FEATURE_NAMES,
    LIBRARY_FIELDS,
    QualityConfig,
    canonical_quats,
    gripper_width,
    motion_effectiveness,
    motion_smoothness,
    window_features,
)
from agentic_exec.method.references import ReferenceLibrary

__all__ = [
    "FEATURE_DIM",
    "FEATURE_NAMES",
    "LIBRARY_FIELDS",
    "QualityConfig",
    "QualityMonitor",
    "QualitySample",
    "canonical_quats",
    "ema",
    "gripper_width",
    "local_score",
    "motion_effectiveness",
    "motion_smoothness",
    "sigmoid",
    "window_features",
]

_ROW = FEATURE_DIM + 1  # the monitor's per-step row, see QualityMonitor

def _floats(x, n: int) -> list[float]:
    """The first n entries as Python floats (ndarray.tolist is far cheaper than float() per item)."""
    return x[:n].tolist() if isinstance(x, np.ndarray) else [float(v) for v in x[:n]]


def sigmoid(x: float) -> float:
    return 1.0 / (1.0 + math.exp(-x)) if x >= 0 else math.exp(x) / (1.0 + math.exp(x))


def local_score(e_norm: float, s: float, cfg: QualityConfig) -> float:
    """The un-smoothed local quality sigmoid(k (w1 E_norm + w2 S - b))."""
    return sigmoid(cfg.k * (cfg.w1 * e_norm + cfg.w2 * s - cfg.b))


def ema(previous: float, value: float, beta: float) -> float:
    """beta previous + (1 - beta) value."""
    return beta * previous + (1.0 - beta) * value


# --- streaming monitor -----------------------------------------------------------------------


class QualitySample(NamedTuple):
    """What `QualityMonitor.update` reports for one nominal step (`step` counts from 0).

    E, E_norm, S and d are NaN while the window fills (`ready=False`); d is also NaN without a
    library. progress_bin is -1 without a library."""

    step: int
    ready: bool
    q_local: float
    q_global: float
    q_agg: float
    E: float
    E_norm: float
    S: float
    d: float
    progress_bin: int


class QualityMonitor:
    """Streaming q_local / q_global for one episode, fed one nominal step at a time.

    `library` supplies the reference features, z-score statistics, bins and (when the config's
    c / alpha are None) the calibrated constants. Without a library q_global holds 1.0 and c must
    be set. Call `reset()` at the start of each episode.

    The window is kept as running sums over a ring of per-step rows rather than by calling the
    pure functions above (numpy's per-call overhead on 10-row arrays would dominate); the results
    equal theirs to float rounding (tests/unit/test_quality.py checks it).
    """

    def __init__(self, config: QualityConfig | None = None, library: ReferenceLibrary | None = None):
        cfg = config or (library.config if library is not None else QualityConfig())
        if library is not None:
            mismatched = [n for n in LIBRARY_FIELDS if getattr(cfg, n) != getattr(library.config, n)]
            if mismatched:
                raise ValueError(f"config differs from the library's in {mismatched}; features would not compare")
        c = cfg.c if cfg.c is not None else (library.c if library is not None else None)
        alpha = cfg.alpha if cfg.alpha is not None else (library.alpha if library is not None else None)
        if c is None:
            raise ValueError("QualityConfig.c is None and there is no library to take a calibrated c from")
        self.config, self.library, self.c, self.alpha = cfg, library, float(c), alpha
        # Row per step: pos(3) quat(4) width(1) action(7) | translation m, speed, speed^2.
        self._rows = np.zeros((cfg.window, _ROW))
        self._hemisphere = tuple(cfg.quat_hemisphere)
        self.reset()

    def reset(self) -> None:
        """Start a new episode: empty window, q_local = q_global = 1."""
        self.step = 0
        self.q_local = 1.0
        self.q_global = 1.0
        self._rows[:] = 0.0
        self._sum = np.zeros(_ROW)
        self._positions: list[tuple[float, float, float]] = [(0.0, 0.0, 0.0)] * self.config.window
        self._head = -1

    @property
    def q_agg(self) -> float:
        return self.config.lam * self.q_local + (1.0 - self.config.lam) * self.q_global

    def update(self, eef_pos, eef_quat, gripper_qpos, action) -> QualitySample:
        """Add one nominal step and return the scores.

        eef_pos [3] (m), eef_quat [4] (x, y, z, w) and gripper_qpos [2] are the state reached
        *after* executing `action` [7] (raw OSC_POSE in [-1, 1]). Raises ValueError on non-finite
        input (the state is then unchanged)."""
        cfg, w = self.config, self.config.window
        px, py, pz = _floats(eef_pos, 3)
        quat = _floats(eef_quat, 4)
        hx, hy, hz, hw = self._hemisphere
        if quat[0] * hx + quat[1] * hy + quat[2] * hz + quat[3] * hw < 0.0:
            quat = [-q for q in quat]
        act = _floats(action, 7)
        g0, g1 = _floats(gripper_qpos, 2)
        if not math.isfinite(px + py + pz + sum(quat) + g0 + g1 + sum(act)):
            # a NaN would stay in the EMA for the rest of the episode
            raise ValueError(f"non-finite step input at step {self.step}")
        qx, qy, qz = self._positions[self._head] if self.step else (px, py, pz)
        speed = math.sqrt((px - qx) ** 2 + (py - qy) ** 2 + (pz - qz) ** 2)
        translation = math.sqrt(act[0] ** 2 + act[1] ** 2 + act[2] ** 2) * cfg.action_scale
        row = np.array([px, py, pz, *quat, g0 - g1, *act, translation,
                        speed, speed * speed])  # fmt: skip
        self._head = head = (self._head + 1) % w
        rows = self._rows
        self._sum -= rows[head]
        self._sum += row
        rows[head] = row
        self._positions[head] = (px, py, pz)
        if head == w - 1:  # re-sum once per lap so rounding cannot accumulate over an episode
            self._sum = self._rows.sum(axis=0)
        step, self.step = self.step, self.step + 1
        if step < w - 1:
            nan = math.nan
            return QualitySample(step, False, self.q_local, self.q_global, self.q_agg, nan, nan, nan, nan, -1)

        oldest = (head + 1) % w
        ox, oy, oz = self._positions[oldest]
        net = math.sqrt((px - ox) ** 2 + (py - oy) ** 2 + (pz - oz) ** 2)
        sums = self._sum.tolist()
        e = (net / (w - 1)) / (sums[15] / w + cfg.eps)
        # speeds of the window are those of its W - 1 newest rows (the oldest row's speed leads into it)
        n_v = w - 1
        v_old, v2_old = rows[oldest, 16:18].tolist()
        mean_v = (sums[16] - v_old) / n_v
        var_v = max((sums[17] - v2_old) / n_v - mean_v * mean_v, 0.0)
        s = 1.0 / (1.0 + var_v / (mean_v * mean_v + cfg.eps_smoothness))
        e_norm = e / (e + self.c)
        self.q_local = ema(self.q_local, local_score(e_norm, s, cfg), cfg.beta)

        d, progress_bin = math.nan, -1
        if self.library is not None:
            z = self._sum[:FEATURE_DIM] / w  # same order as FEATURE_NAMES up to the last two
            z[15], z[16] = net, sums[15] / w
            progress_bin = self.library.progress_bin(step)
            d = self.library.nearest_distance(z, progress_bin)
            self.q_global = ema(self.q_global, math.exp(-self.alpha * d), cfg.beta)
        return QualitySample(step, True, self.q_local, self.q_global, self.q_agg, e, e_norm, s, d, progress_bin)

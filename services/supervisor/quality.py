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
from dataclasses import asdict, dataclass, fields
from typing import TYPE_CHECKING, NamedTuple

import numpy as np

if TYPE_CHECKING:
    from services.supervisor.references import ReferenceLibrary

#: Names of the 17 entries of z_t, in order.
FEATURE_NAMES: tuple[str, ...] = (
    *(f"eef_pos_{a}" for a in "xyz"),
    *(f"eef_quat_{a}" for a in "xyzw"),
    "gripper_width",
    *(f"action_{i}" for i in range(7)),
    "net_displacement",
    "action_magnitude",
)
FEATURE_DIM = len(FEATURE_NAMES)
_ROW = FEATURE_DIM + 1  # the monitor's per-step row, see QualityMonitor

#: Config fields that shape z_t, the bins, d_t or the calibration of c and alpha: a monitor must
#: share them with the library it uses.
LIBRARY_FIELDS: tuple[str, ...] = ("window", "action_scale", "eps", "quat_hemisphere", "bins", "k_nn", "std_floor")


@dataclass(frozen=True)
class QualityConfig:
    """Every constant of the execution-quality metrics; see docs/quality.md for the reasons."""

    window: int = 10
    """W: steps in the sliding window (0.5 s at LIBERO's 20 Hz)."""
    action_scale: float = 0.05
    """Metres per unit of translational action (LIBERO OSC_POSE output_max)."""
    eps: float = 1e-3
    """E's denominator guard, metres per step: commands below ~1 mm/step count as no command."""
    eps_smoothness: float = 1e-8
    """S's denominator guard, m^2: speeds below ~0.1 mm/step count as standing still (S -> 1)."""
    c: float | None = None
    """E_norm saturation constant; None: the library's calibrated value (median reference E)."""
    k: float = 10.0
    """Sigmoid sensitivity."""
    b: float = 0.5
    """Sigmoid threshold on w1 E_norm + w2 S."""
    w1: float = 0.6
    """Weight of E_norm (stagnation is the failure mode local quality exists for)."""
    w2: float = 0.4
    """Weight of S."""
    beta: float = 0.9
    """EMA factor of both scores (time constant ~10 steps = 2 decision intervals)."""
    alpha: float | None = None
    """Sensitivity of exp(-alpha d); None: the library's calibrated value."""
    alpha_target_score: float = 0.8
    """Calibration: the median reference-to-reference distance scores exp(-alpha d) = this."""
    lam: float = 0.5
    """lambda in q_agg = lambda q_local + (1 - lambda) q_global."""
    bins: int = 10
    """B: progress bins of the reference library."""
    k_nn: int = 5
    """Neighbours averaged for d_t."""
    std_floor: float = 1e-2
    """Lower bound on each feature's reference std before z-scoring."""
    quat_hemisphere: tuple[float, float, float, float] = (1.0, 0.0, 0.0, 0.0)
    """Quaternions (x, y, z, w) are sign-flipped onto this one's hemisphere before averaging:
    LIBERO's home orientation (gripper down) has w ~ 0, where robosuite's w >= 0 convention flips."""

    def __post_init__(self) -> None:
        positive = ["action_scale", "eps", "eps_smoothness", "k", "std_floor"]
        problems = [f"{name}={getattr(self, name)} must be > 0" for name in positive if not getattr(self, name) > 0]
        for name in ("c", "alpha"):
            value = getattr(self, name)
            if value is not None and not value > 0:
                problems.append(f"{name}={value} must be > 0 or None")
        if self.window < 3:
            problems.append(f"window={self.window} must be >= 3 (S needs two speeds)")
        if self.bins < 1 or self.k_nn < 1:
            problems.append(f"bins={self.bins} and k_nn={self.k_nn} must be >= 1")
        for name in ("beta", "lam", "w1", "w2"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                problems.append(f"{name}={getattr(self, name)} must be in [0, 1]")
        if not 0.0 < self.alpha_target_score < 1.0:
            problems.append(f"alpha_target_score={self.alpha_target_score} must be in (0, 1)")
        if len(self.quat_hemisphere) != 4 or not np.linalg.norm(self.quat_hemisphere) > 0:
            problems.append(f"quat_hemisphere={self.quat_hemisphere} must be a non-zero 4-vector")
        if problems:
            raise ValueError("invalid QualityConfig: " + "; ".join(problems))
        object.__setattr__(self, "quat_hemisphere", tuple(float(x) for x in self.quat_hemisphere))

    def to_dict(self) -> dict:
        """JSON-able form; `from_dict(to_dict())` is the identity."""
        out = asdict(self)
        out["quat_hemisphere"] = list(self.quat_hemisphere)
        return out

    @classmethod
    def from_dict(cls, data: dict) -> QualityConfig:
        """Inverse of `to_dict`; unknown keys are an error (a file from a newer version)."""
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(data) - known)
        if unknown:
            raise ValueError(f"unknown QualityConfig fields {unknown}")
        data = dict(data)
        if "quat_hemisphere" in data:
            data["quat_hemisphere"] = tuple(data["quat_hemisphere"])
        return cls(**data)


# --- pure functions; each works on one window [W, d] or a batch [..., W, d] -----------------


def _translation_m(actions: np.ndarray, action_scale: float) -> np.ndarray:
    """Commanded translation per step in metres, [..., W]."""
    return np.linalg.norm(actions[..., :3], axis=-1) * action_scale


def motion_effectiveness(positions: np.ndarray, actions: np.ndarray, action_scale: float, eps: float) -> np.ndarray:
    """E over windows: net displacement per step over mean commanded translation per step.

    positions [..., W, 3] (m), actions [..., W, 7] (raw OSC_POSE); returns [...].
    """
    window = positions.shape[-2]
    net = np.linalg.norm(positions[..., -1, :] - positions[..., 0, :], axis=-1)
    return (net / (window - 1)) / (_translation_m(actions, action_scale).mean(axis=-1) + eps)


def motion_smoothness(positions: np.ndarray, eps: float) -> np.ndarray:
    """S over windows: 1 / (1 + var(v) / (mean(v)^2 + eps)), v the W - 1 step speeds; in (0, 1]."""
    speeds = np.linalg.norm(np.diff(positions, axis=-2), axis=-1)
    return 1.0 / (1.0 + speeds.var(axis=-1) / (speeds.mean(axis=-1) ** 2 + eps))


def canonical_quats(quats: np.ndarray, hemisphere: tuple[float, ...]) -> np.ndarray:
    """Quaternions [..., 4] sign-flipped so their dot product with `hemisphere` is >= 0."""
    sign = np.where(quats @ np.asarray(hemisphere) < 0.0, -1.0, 1.0)
    return quats * sign[..., None]


def window_features(
    positions: np.ndarray,
    quats: np.ndarray,
    widths: np.ndarray,
    actions: np.ndarray,
    action_scale: float,
    hemisphere: tuple[float, ...] | None = QualityConfig.quat_hemisphere,
) -> np.ndarray:
    """z_t of windows (unnormalised): positions [..., W, 3], quats [..., W, 4] (x, y, z, w),
    widths [..., W], actions [..., W, 7] -> [..., 17] in FEATURE_NAMES order.

    Quaternions are first flipped onto `hemisphere`'s side; None: they already are."""
    if hemisphere is not None:
        quats = canonical_quats(quats, hemisphere)
    net = np.linalg.norm(positions[..., -1, :] - positions[..., 0, :], axis=-1)
    return np.concatenate(
        [
            positions.mean(axis=-2),
            quats.mean(axis=-2),
            widths.mean(axis=-1)[..., None],
            actions.mean(axis=-2),
            net[..., None],
            _translation_m(actions, action_scale).mean(axis=-1)[..., None],
        ],
        axis=-1,
    )


def gripper_width(gripper_qpos: np.ndarray) -> np.ndarray:
    """Finger opening (m) from the two Panda finger joints (the second is negative when open)."""
    return gripper_qpos[..., 0] - gripper_qpos[..., 1]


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

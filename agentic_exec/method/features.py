"""The constants of execution quality and the per-window feature maths both the streaming
monitor (`quality.py`) and the reference library (`references.py`) compute; see
docs/method.md (Execution quality) for the definitions and docs/quality.md for every default.
"""

from __future__ import annotations

import numpy as np

from agentic_exec.config import Config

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

#: Config fields that shape z_t, the bins, d_t or the calibration of c and alpha: a monitor must
#: share them with the library it uses.
LIBRARY_FIELDS: tuple[str, ...] = ("window", "action_scale", "eps", "quat_hemisphere", "bins", "k_nn", "std_floor")


class QualityConfig(Config):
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

    def check(self) -> list[str]:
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
        return problems

    @classmethod
    def from_dict(cls, data: dict) -> QualityConfig:
        """Inverse of `to_dict`; unknown keys are an error (a file from a newer version)."""
        known = set(cls.model_fields)
        unknown = sorted(set(data) - known)
        if unknown:
            raise ValueError(f"unknown QualityConfig fields {unknown}")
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
    hemisphere: tuple[float, ...] | None = QualityConfig.model_fields["quat_hemisphere"].default,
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

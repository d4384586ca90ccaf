"""The stage-aware reference library behind q_global (paper §IV-A, docs/method.md#reference-libraries).

Built from N successful trajectories of one policy x suite x task. Every full-window feature
z_t (t = W-1..T-1, pairs as in `quality`) is filed under progress bin floor(B t / T), T that
trajectory's length. The library also holds the z-score statistics, the calibrated c (median
reference E) and alpha (the median leave-one-trajectory-out k-NN distance d scores
exp(-alpha d) = alpha_target_score), and the mean successful length used as the run-time
progress estimate.

File: one `.npz` per policy x suite x task, named by `library_filename`, holding plain arrays
and a JSON `metadata` string (see docs/quality.md); read with `allow_pickle=False`.
"""

from __future__ import annotations

import json
import math
import re
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path

import numpy as np
from numpy.lib.stride_tricks import sliding_window_view

from agentic_exec.method.features import (
    FEATURE_DIM,
    FEATURE_NAMES,
    QualityConfig,
    gripper_width,
    motion_effectiveness,
    window_features,
)

FORMAT_NAME = "agentic-exec/reference-library"
FORMAT_VERSION = 1
_ARRAYS = ("features", "bins", "trajectory", "steps", "lengths", "z_mean", "z_std", "metadata")


class LibraryFormatError(ValueError):
    """The file is not a reference library this code can read (format or version)."""


class LibraryMismatchError(ValueError):
    """The library is for another policy, suite or task than the caller asked for."""


def library_filename(policy: str, suite: str, task_index: int) -> str:
    """`<policy>__<suite>__task<NN>.npz`. Characters other than [A-Za-z0-9._-] become '-' and runs
    of '_' shrink to one, so '__' only separates; the exact names live in the metadata and are
    checked on load."""

    def clean(name: str) -> str:
        name = re.sub(r"_{2,}", "_", re.sub(r"[^A-Za-z0-9._-]+", "-", name))
        return name.strip("-_") or "unnamed"

    return f"{clean(policy)}__{clean(suite)}__task{int(task_index):02d}.npz"


@dataclass(frozen=True)
class Trajectory:
    """One episode's nominal steps: proprio [T + 1, 16] (STATE_LAYOUT) and actions [T, 7]."""

    proprio: np.ndarray
    actions: np.ndarray
    success: bool | None = None

    def __post_init__(self) -> None:
        p, a = self.proprio, self.actions
        if p.ndim != 2 or p.shape[1] < 9 or a.ndim != 2 or a.shape[1] != 7 or p.shape[0] != a.shape[0] + 1:
            raise ValueError(f"need proprio [T+1, 16] and actions [T, 7], got {p.shape} and {a.shape}")


def as_trajectory(item) -> Trajectory:
    """A Trajectory from a Trajectory, an EpisodeRecord-like object (.proprio, .actions, .success),
    a (proprio, actions) pair, or the path of an episode `.npz`."""
    if isinstance(item, Trajectory):
        return item
    if isinstance(item, str | Path):
        with np.load(item, allow_pickle=False) as data:
            success = bool(data["success"]) if "success" in data.files else None
            return Trajectory(np.asarray(data["proprio"], float), np.asarray(data["actions"], float), success)
    if hasattr(item, "proprio") and hasattr(item, "actions"):
        success = getattr(item, "success", None)
        return Trajectory(np.asarray(item.proprio, float), np.asarray(item.actions, float), success)
    proprio, actions = item
    return Trajectory(np.asarray(proprio, float), np.asarray(actions, float))


def trajectory_windows(traj: Trajectory, cfg: QualityConfig) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(features [n, 17], E [n], steps [n]) of every full window; n = T - W + 1, steps W-1..T-1."""
    w, reached = cfg.window, traj.proprio[1:]  # pair t = (pose after action t, action t)
    if reached.shape[0] < w:
        return np.zeros((0, FEATURE_DIM)), np.zeros(0), np.zeros(0, dtype=int)

    def windows(x: np.ndarray) -> np.ndarray:  # [T, d] -> [n, W, d]
        return np.moveaxis(sliding_window_view(x, w, axis=0), -1, -2)

    pos, quat, act = windows(reached[:, 0:3]), windows(reached[:, 3:7]), windows(traj.actions)
    widths = sliding_window_view(gripper_width(reached[:, 7:9]), w)
    feats = window_features(pos, quat, widths, act, cfg.action_scale, cfg.quat_hemisphere)
    e = motion_effectiveness(pos, act, cfg.action_scale, cfg.eps)
    return feats, e, np.arange(w - 1, reached.shape[0])


def loo_knn_distances(points: np.ndarray, groups: np.ndarray, k: int, block: int = 512) -> np.ndarray:
    """For each point, the mean Euclidean distance to its k nearest points of *other* groups
    (fewer if fewer exist; NaN if none). points [n, d], groups [n]."""
    sq = (points**2).sum(axis=1)
    out = np.full(len(points), np.nan)
    for lo in range(0, len(points), block):
        rows = slice(lo, lo + block)
        d2 = np.maximum(sq[rows, None] + sq[None, :] - 2.0 * points[rows] @ points.T, 0.0)
        d2[groups[rows, None] == groups[None, :]] = np.inf
        kk = min(k, d2.shape[1])
        nearest = np.sqrt(np.partition(d2, kk - 1, axis=1)[:, :kk])
        finite = np.isfinite(nearest)
        counts = finite.sum(axis=1)
        sums = np.where(finite, nearest, 0.0).sum(axis=1)
        out[rows] = np.where(counts > 0, sums / np.maximum(counts, 1), np.nan)
    return out


class ReferenceLibrary:
    """Reference features of one policy x suite x task, binned by progress, with calibration.

    Build with `build`, persist with `save` / `load`. `nearest_distance(z, bin)` is d_t."""

    def __init__(self, *, config: QualityConfig, features, bins, trajectory, steps, lengths, meta: dict):
        self.config = config
        self.features = np.asarray(features, dtype=float)
        self.bins = np.asarray(bins, dtype=np.int64)
        self.trajectory = np.asarray(trajectory, dtype=np.int64)
        self.steps = np.asarray(steps, dtype=np.int64)
        self.lengths = np.asarray(lengths, dtype=np.int64)
        self.meta = dict(meta)
        self.policy, self.policy_version = meta["policy"], meta.get("policy_version", "")
        self.suite, self.task_index = meta["suite"], int(meta["task_index"])
        self.c, self.alpha = float(meta["c"]), float(meta["alpha"])
        self.median_distance = float(meta["median_distance"])
        self.mean_length = float(self.lengths.mean())
        self.z_mean = self.features.mean(axis=0)
        self.z_std = np.maximum(self.features.std(axis=0), config.std_floor)
        self._inv_std = 1.0 / self.z_std
        normed = (self.features - self.z_mean) * self._inv_std
        self._binned = [np.ascontiguousarray(normed[self.bins == b]) for b in range(config.bins)]
        # Run-time form of |x - z|^2 = |x|^2 - 2 x.z + |z|^2: the transposed points times -2, and |x|^2.
        self._neg2t = [np.ascontiguousarray(-2.0 * x.T) for x in self._binned]
        self._sq = [(x**2).sum(axis=1) for x in self._binned]
        filled = [b for b in range(config.bins) if len(self._binned[b])]
        if not filled:
            raise ValueError("the library holds no features (every trajectory is shorter than the window)")
        # An empty bin (short references leave bin 0 empty) borrows the nearest filled one.
        self._lookup = [min(filled, key=lambda f, b=b: (abs(f - b), f)) for b in range(config.bins)]

    @classmethod
    def build(
        cls,
        trajectories,
        *,
        policy: str,
        suite: str,
        task_index: int,
        policy_version: str = "",
        config: QualityConfig | None = None,
    ) -> ReferenceLibrary:
        """From >= 2 successful trajectories (anything `as_trajectory` accepts). A trajectory
        known to have failed is an error: the library must only describe success."""
        cfg = config or QualityConfig()
        trajs = [as_trajectory(t) for t in trajectories]
        failed = [i for i, t in enumerate(trajs) if t.success is False]
        if failed:
            raise ValueError(f"trajectories {failed} are not successful; references must be")
        if len(trajs) < 2:
            raise ValueError(f"need >= 2 trajectories (leave-one-out calibration), got {len(trajs)}")
        feats, es, bins, owner, steps = [], [], [], [], []
        for i, traj in enumerate(trajs):
            f, e, t = trajectory_windows(traj, cfg)
            length = traj.actions.shape[0]
            feats.append(f)
            es.append(e)
            bins.append(np.minimum(cfg.bins * t // length, cfg.bins - 1))
            owner.append(np.full(len(t), i))
            steps.append(t)
        meta = {
            "policy": policy,
            "policy_version": policy_version,
            "suite": suite,
            "task_index": int(task_index),
            "created": datetime.now(UTC).isoformat(timespec="seconds"),
            "c": math.nan,
            "alpha": math.nan,
            "median_distance": math.nan,
        }
        lib = cls(
            config=cfg,
            features=np.concatenate(feats),
            bins=np.concatenate(bins),
            trajectory=np.concatenate(owner),
            steps=np.concatenate(steps),
            lengths=[t.actions.shape[0] for t in trajs],
            meta=meta,
        )
        # Calibrate in the library's own z-scored space, as run time will measure.
        per_bin = [lib.trajectory[lib.bins == b] for b in range(cfg.bins)]
        distances = np.concatenate([loo_knn_distances(lib._binned[b], per_bin[b], cfg.k_nn) for b in range(cfg.bins)])
        distances = distances[np.isfinite(distances)]
        median_distance = float(np.median(distances)) if len(distances) else 0.0
        if not median_distance > 0:
            raise ValueError("reference-to-reference distances are all zero; cannot calibrate alpha")
        c = float(np.median(np.concatenate(es)))
        if not c > 0:
            raise ValueError("median reference E is 0 (the references do not move); cannot calibrate c")
        lib.c, lib.alpha, lib.median_distance = c, -math.log(cfg.alpha_target_score) / median_distance, median_distance
        lib.meta.update(c=lib.c, alpha=lib.alpha, median_distance=median_distance)
        return lib

    # --- run time ------------------------------------------------------------------------

    def progress_bin(self, step: int) -> int:
        """Bin of nominal step `step` (from 0) under progress = step / mean successful length."""
        b = int(self.config.bins * step / self.mean_length)
        return min(max(b, 0), self.config.bins - 1)

    def nearest_distance(self, z: np.ndarray, progress_bin: int) -> float:
        """d_t: mean Euclidean distance from the z-scored `z` [17] to its k_nn nearest reference
        features in `progress_bin` (all of them if fewer; an empty bin uses the nearest filled one)."""
        b = self._lookup[progress_bin]
        zn = (z - self.z_mean) * self._inv_std
        d2 = zn @ self._neg2t[b]
        d2 += self._sq[b]
        k = self.config.k_nn
        if len(d2) > k:
            d2 = np.partition(d2, k - 1)[:k]
        zz = float(zn @ zn)
        nearest = d2.tolist()  # k floats: plain Python is cheaper than more numpy calls
        return sum(math.sqrt(max(x + zz, 0.0)) for x in nearest) / len(nearest)

    def bin_sizes(self) -> list[int]:
        return [len(x) for x in self._binned]

    # --- persistence ---------------------------------------------------------------------

    def save(self, directory: str | Path) -> Path:
        """Write `<directory>/<library_filename>` and return its path."""
        directory = Path(directory)
        directory.mkdir(parents=True, exist_ok=True)
        path = directory / library_filename(self.policy, self.suite, self.task_index)
        meta = {
            **self.meta,
            "format": FORMAT_NAME,
            "format_version": FORMAT_VERSION,
            "n_trajectories": len(self.lengths),
            "mean_length": self.mean_length,
            "quality_config": self.config.to_dict(),
            "feature_names": list(FEATURE_NAMES),
        }
        np.savez_compressed(
            path,
            features=self.features,
            bins=self.bins.astype(np.int16),
            trajectory=self.trajectory.astype(np.int32),
            steps=self.steps.astype(np.int32),
            lengths=self.lengths.astype(np.int32),
            z_mean=self.z_mean,
            z_std=self.z_std,
            metadata=np.array(json.dumps(meta)),
        )
        return path

    @classmethod
    def load(
        cls, path: str | Path, *, policy: str | None = None, suite: str | None = None, task_index: int | None = None
    ) -> ReferenceLibrary:
        """Read a library; raises LibraryFormatError for a foreign file or another format version,
        LibraryMismatchError when policy / suite / task_index are given and differ."""
        try:
            with np.load(path, allow_pickle=False) as data:
                missing = [k for k in _ARRAYS if k not in data.files]
                if missing:
                    raise LibraryFormatError(f"{path}: not a reference library (lacks {missing})")
                arrays = {k: data[k] for k in _ARRAYS}
            meta = json.loads(str(arrays.pop("metadata")[()]))
        except (OSError, ValueError) as exc:
            if isinstance(exc, LibraryFormatError):
                raise
            raise LibraryFormatError(f"{path}: cannot read as a reference library: {exc}") from exc
        if meta.get("format") != FORMAT_NAME or meta.get("format_version") != FORMAT_VERSION:
            raise LibraryFormatError(
                f"{path}: format {meta.get('format')!r} version {meta.get('format_version')!r}; "
                f"this code reads {FORMAT_NAME!r} version {FORMAT_VERSION}"
            )
        wanted = {"policy": policy, "suite": suite, "task_index": task_index}
        wrong = {k: (meta[k], v) for k, v in wanted.items() if v is not None and meta[k] != v}
        if wrong:
            detail = ", ".join(f"{k} is {have!r}, wanted {want!r}" for k, (have, want) in wrong.items())
            raise LibraryMismatchError(f"{path}: library for another task: {detail}")
        config = QualityConfig.from_dict(meta["quality_config"])
        lib = cls(config=config, features=arrays["features"], bins=arrays["bins"], trajectory=arrays["trajectory"],
                  steps=arrays["steps"], lengths=arrays["lengths"], meta=meta)  # fmt: skip
        if not (np.allclose(lib.z_mean, arrays["z_mean"]) and np.allclose(lib.z_std, arrays["z_std"])):
            raise LibraryFormatError(f"{path}: stored z-score statistics do not match the stored features")
        return lib

    @classmethod
    def find(cls, directory: str | Path, policy: str, suite: str, task_index: int) -> ReferenceLibrary:
        """Load the library for policy x suite x task from `directory` by the file-name convention."""
        path = Path(directory) / library_filename(policy, suite, task_index)
        if not path.exists():
            raise FileNotFoundError(f"no reference library {path.name} in {directory}")
        return cls.load(path, policy=policy, suite=suite, task_index=task_index)

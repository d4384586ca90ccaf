"""Demonstration files: the HDF5 layout LIBERO's and robomimic's datasets use, and the one
mapping from an `Observation` to the low-dimensional observation keys stored in them.

Layout (docs/diffusion_policy.md#demonstration-files):

    data/                      attrs: total, num_demos, env_args (JSON), problem_info (JSON),
                                      bddl_file_name, env_name, agentic_exec (JSON, ours)
    data/demo_<i>/             attrs: num_samples, init_state (flattened MuJoCo state, when known)
    data/demo_<i>/actions      [T, 7] float32, OSC_POSE deltas in [-1, 1], gripper -1 open / +1 close:
                               what the demonstrator commanded (the labels a policy imitates)
    data/demo_<i>/executed_actions  [T, 7] what the robot executed, only where a disturbance
                               replaced some commands (optional; replay these with `states`)
    data/demo_<i>/obs/<key>    [T, ...] the observation before each action
    data/demo_<i>/rewards      [T], dones [T] (1 on the last step, as LIBERO writes them)
    data/demo_<i>/states       [T, n] flattened MuJoCo states (optional)
    mask/<name>                demo names (bytes), e.g. "train", "valid" (optional)

`demo_observation(obs)` is the only place observation keys are made: the recorder stores its
output and the `diffusion` backend feeds the same function's output to the network, so what a
policy sees when served is exactly what it was trained on. `load_demos` reads our files and a
user's own LIBERO (or robomimic low-dim) files through the same code.

h5py is imported inside the functions that need it, so importing this module stays cheap.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import re
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from agentic_exec.observation import Observation
from agentic_exec.rotations import quat2axisangle

#: LIBERO's proprioceptive observation keys, in the order the policy concatenates them.
PROPRIO_KEYS: tuple[str, ...] = ("ee_pos", "ee_ori", "gripper_states", "joint_states")
#: Keys derived from others (LIBERO writes ee_states = [ee_pos, ee_ori]); never fed twice.
DERIVED_KEYS: frozenset[str] = frozenset({"ee_states"})
#: Suffix of a body's position relative to the gripper, `<body>_pos_rel` = `<body>_pos` - `ee_pos`:
#: not stored, computed from the two wherever a policy observes it (TrainPolicyConfig.relative_objects).
RELATIVE_SUFFIX = "_pos_rel"
#: Our camera names -> LIBERO's image observation keys.
IMAGE_KEYS: dict[str, str] = {"agentview": "agentview_rgb", "wrist": "eye_in_hand_rgb"}
#: Suffixes of `Observation.privileged` keys that are object state (sim_worker/privileged.py).
_OBJECT_SUFFIXES = ("/pos", "/quat", "/joints")


class DemoError(ValueError):
    """A demonstration file that cannot be read (missing, not HDF5, not this layout); the
    message names the file and what is wrong."""


@dataclass
class Demo:
    """One demonstration: T actions and the T observations they were taken from."""

    actions: np.ndarray
    obs: dict[str, np.ndarray]
    rewards: np.ndarray | None = None
    dones: np.ndarray | None = None
    states: np.ndarray | None = None
    attrs: dict = field(default_factory=dict)
    name: str = ""
    #: What the robot executed where it differs from `actions` (a disturbance replaced commands).
    executed_actions: np.ndarray | None = None

    def __len__(self) -> int:
        return len(self.actions)


@dataclass
class DemoSet:
    """The demonstrations of one file and the file's `data` attributes (JSON ones parsed)."""

    demos: list[Demo]
    attrs: dict = field(default_factory=dict)
    mask: dict[str, list[str]] = field(default_factory=dict)
    path: Path | None = None

    @property
    def obs_keys(self) -> list[str]:
        """Low-dimensional observation keys present in every demonstration, in file order."""
        if not self.demos:
            return []
        first = [k for k, v in self.demos[0].obs.items() if np.ndim(v) <= 2 and k not in IMAGE_KEYS.values()]
        return [k for k in first if all(k in d.obs for d in self.demos)]

    def default_policy_keys(self, relative: bool = False) -> list[str]:
        """What a policy trained on this file observes by default: LIBERO's proprioceptive keys
        that are present, then every other low-dimensional key (object poses) in sorted order;
        derived duplicates (ee_states) and images left out. `relative`: every body's position
        as seen from the gripper (`<body>_pos_rel`) in place of its world position."""
        present = self.obs_keys
        proprio = [k for k in PROPRIO_KEYS if k in present]
        rest = sorted(k for k in present if k not in PROPRIO_KEYS and k not in DERIVED_KEYS)
        if relative and "ee_pos" in present:
            rest = [k.removesuffix("_pos") + RELATIVE_SUFFIX if k.endswith("_pos") else k for k in rest]
        return proprio + rest


def _relative_base(key: str) -> str | None:
    return key.removesuffix("_rel") if key.endswith(RELATIVE_SUFFIX) else None


def is_object_position(key: str) -> bool:
    """Whether observation key `key` is a body's position, in the world (`<body>_pos`) or from the
    gripper (`<body>_pos_rel`), not the robot's own (`ee_pos`)."""
    return key not in PROPRIO_KEYS and (key.endswith("_pos") or key.endswith(RELATIVE_SUFFIX))


def has_feature(present, key: str) -> bool:
    """Whether `key` can be read from the keys `present`: stored, or a relative position whose
    body position and `ee_pos` are."""
    base = _relative_base(key)
    return key in present or (base is not None and base in present and "ee_pos" in present)


def feature(values, key: str) -> np.ndarray:
    """`values[key]` (one step's features or a demonstration's obs), computing a relative
    position from its body's position and `ee_pos`; KeyError when neither is there."""
    if key in values:
        return np.asarray(values[key], dtype=np.float32)
    if not has_feature(values, key):
        raise KeyError(key)
    return np.asarray(values[_relative_base(key)], dtype=np.float32) - np.asarray(values["ee_pos"], dtype=np.float32)


def merge_demos(sets: Sequence[DemoSet]) -> DemoSet:
    """The demonstrations of several files of one task as one set (e.g. clean and pushed
    recordings): names become `<file stem>/<name>`, attributes and masks are the first file's.
    Raises DemoError when the files are of different tasks (their `problem_info` differ)."""
    if len(sets) == 1:
        return sets[0]
    tasks = {json.dumps(s.attrs.get("problem_info"), sort_keys=True) for s in sets}
    if len(tasks) > 1:
        listing = "; ".join(f"{s.path}: {s.attrs.get('problem_info')}" for s in sets)
        raise DemoError(f"demonstration files of different tasks cannot be merged ({listing})")
    demos = [
        dataclasses.replace(d, name=f"{s.path.stem if s.path else i}/{d.name}")
        for i, s in enumerate(sets)
        for d in s.demos
    ]
    return DemoSet(demos=demos, attrs=sets[0].attrs, mask=sets[0].mask, path=sets[0].path)


def object_key(privileged_key: str) -> str:
    """ "akita_black_bowl_1/pos" -> "akita_black_bowl_1_pos" (robosuite's object observable
    names; an HDF5 name with "/" would be a nested group)."""
    return privileged_key.replace("/", "_")


def demo_observation(obs: Observation, images: bool = False) -> dict[str, np.ndarray]:
    """The low-dimensional observation of one control step under LIBERO's keys, float32:
    `ee_pos` [3], `ee_ori` [3] (robosuite's quat2axisangle of the eef quaternion, as LIBERO's
    datasets hold it), `ee_states` [6] (both), `gripper_states` [2], `joint_states` [7], and for
    every body of the task (objects and fixtures: privileged keys with a `/bbox`) `<body>_pos`
    [3] and `<body>_quat` [4] (x, y, z, w), plus `<body>_joints` [n] for articulated ones.
    Region sites and constants (boxes, sizes) are left out. With `images`, the cameras the
    observation carries go in as uint8 `agentview_rgb` / `eye_in_hand_rgb`."""
    eef_pos = np.asarray(obs.part("eef_pos"), dtype=np.float32)
    ee_ori = quat2axisangle(obs.part("eef_quat_xyzw")).astype(np.float32)
    out = {
        "ee_pos": eef_pos,
        "ee_ori": ee_ori,
        "ee_states": np.concatenate([eef_pos, ee_ori]),
        "gripper_states": np.asarray(obs.part("gripper_qpos"), dtype=np.float32),
        "joint_states": np.asarray(obs.part("joint_pos"), dtype=np.float32),
    }
    privileged = obs.privileged
    for key in sorted(privileged):
        body, _, _ = key.rpartition("/")
        if key.endswith(_OBJECT_SUFFIXES) and f"{body}/bbox" in privileged:
            out[object_key(key)] = np.asarray(privileged[key], dtype=np.float32).reshape(-1)
    if images:
        for camera, key in IMAGE_KEYS.items():
            if camera in obs.images:
                out[key] = np.asarray(obs.images[camera], dtype=np.uint8)
    return out


def observation_vector(features: dict[str, np.ndarray], keys: Sequence[str]) -> np.ndarray:
    """The policy's input at one step: `keys` of `features` (a `demo_observation`) flattened and
    concatenated in order, float32. `observation_matrix` is the same for a whole demonstration."""
    missing = [k for k in keys if not has_feature(features, k)]
    if missing:
        raise KeyError(f"observation lacks keys {missing} (has {sorted(features)})")
    return np.concatenate([feature(features, k).reshape(-1) for k in keys])


def observation_matrix(demo: Demo, keys: Sequence[str], zeros: dict[str, int] | None = None) -> np.ndarray:
    """[T, D] of a demonstration: `observation_vector` of every step, in one go. `zeros`: keys
    (-> size) that are zeros instead (objects a task's scene lacks, in a policy of several tasks)."""
    zeros = zeros or {}
    missing = [k for k in keys if not has_feature(demo.obs, k) and k not in zeros]
    if missing:
        raise KeyError(f"demonstration {demo.name or '?'} lacks observation keys {missing} (has {sorted(demo.obs)})")
    n = len(demo)
    parts = [np.zeros((n, zeros[k]), np.float32) if k in zeros else feature(demo.obs, k).reshape(n, -1) for k in keys]
    return np.concatenate(parts, axis=1)


def save_demos(path: str | Path, demos: Sequence[Demo], attrs: dict, mask: dict[str, list[str]] | None = None) -> Path:
    """Write `demos` as data/demo_0 ... in LIBERO's layout. `attrs` become attributes of `data`
    (dicts and lists as JSON strings, as LIBERO stores env_args and problem_info); total and
    num_demos are filled in. Written to a temporary name and renamed, so a reader never sees
    half a file."""
    import os

    import h5py

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    with h5py.File(tmp, "w") as f:
        data = f.create_group("data")
        for key, value in attrs.items():
            data.attrs[key] = json.dumps(value) if isinstance(value, dict | list) else value
        total = 0
        for i, demo in enumerate(demos):
            group = data.create_group(f"demo_{i}")
            n = len(demo)
            group.create_dataset("actions", data=np.asarray(demo.actions, dtype=np.float32))
            obs_group = group.create_group("obs")
            for key, value in demo.obs.items():
                value = np.asarray(value)
                if len(value) != n:
                    raise ValueError(f"demo {i}: obs/{key} has {len(value)} rows, actions {n}")
                obs_group.create_dataset(key, data=value, compression="gzip" if value.dtype == np.uint8 else None)
            rewards = np.zeros(n, dtype=np.uint8) if demo.rewards is None else demo.rewards
            dones = np.zeros(n, dtype=np.uint8) if demo.dones is None else demo.dones
            if demo.dones is None and n:
                dones[-1] = 1
            if demo.rewards is None and n:
                rewards[-1] = 1
            group.create_dataset("rewards", data=rewards)
            group.create_dataset("dones", data=dones)
            if demo.states is not None:
                group.create_dataset("states", data=np.asarray(demo.states))
            if demo.executed_actions is not None:
                group.create_dataset("executed_actions", data=np.asarray(demo.executed_actions, dtype=np.float32))
            for key, value in demo.attrs.items():
                group.attrs[key] = json.dumps(value) if isinstance(value, dict | list) else value
            group.attrs["num_samples"] = n
            total += n
        data.attrs["total"] = total
        data.attrs["num_demos"] = len(demos)
        if mask:
            mask_group = f.create_group("mask")
            for name, members in mask.items():
                mask_group.create_dataset(name, data=np.array([m.encode() for m in members], dtype="S"))
    os.replace(tmp, path)
    return path


def _natural(name: str) -> tuple:
    return tuple(int(t) if t.isdigit() else t for t in re.split(r"(\d+)", name))


def _attr(value):
    """An HDF5 attribute as Python: bytes decoded, JSON strings of dicts/lists parsed."""
    if isinstance(value, bytes):
        value = value.decode()
    if isinstance(value, np.ndarray):
        return value
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, str) and value[:1] in "{[":
        try:
            return json.loads(value)
        except json.JSONDecodeError:
            return value
    return value


@contextlib.contextmanager
def _opened(path: Path):
    """(the open file, its `data` group) of a demonstration file; DemoError for a missing file, a
    file that is not HDF5 or one without a `data` group."""
    import h5py

    if not path.is_file():
        raise DemoError(f"no demonstration file at {path}")
    try:
        f = h5py.File(path, "r")
    except OSError as exc:
        raise DemoError(f"{path}: not an HDF5 file ({exc})") from exc
    with f:
        if "data" not in f or not isinstance(f["data"], h5py.Group):
            raise DemoError(f"{path}: no 'data' group; not a LIBERO/robomimic demonstration file")
        yield f, f["data"]


def file_attributes(path: str | Path) -> dict:
    """The `data` attributes of a demonstration file (JSON ones parsed), without reading its
    demonstrations; DemoError when it is not one."""
    with _opened(Path(path)) as (_, data):
        return {k: _attr(v) for k, v in data.attrs.items()}


def load_demos(path: str | Path, images: bool = False, demos: Sequence[str] | None = None) -> DemoSet:
    """Read a demonstration file: ours, a LIBERO dataset (`*_demo.hdf5`) or a robomimic low-dim
    one. Demonstrations come in natural order of their names (demo_2 before demo_10); `demos`
    picks some by name (e.g. a mask's). Image observations (images and depth maps: 3 or more
    dimensions) are skipped unless `images`, since a LIBERO file holds hundreds of MB of them. Raises
    DemoError for a missing file, a file that is not HDF5, or one without a `data` group of
    demonstrations with actions."""
    import h5py

    path = Path(path)
    with _opened(path) as (f, data):
        names = sorted((k for k in data if isinstance(data[k], h5py.Group)), key=_natural)
        if demos is not None:
            unknown = sorted(set(demos) - set(names))
            if unknown:
                raise DemoError(f"{path}: no demonstrations {unknown}")
            names = [n for n in names if n in set(demos)]
        out = []
        for name in names:
            group = data[name]
            if "actions" not in group:
                raise DemoError(f"{path}: data/{name} has no 'actions'")
            obs = {}
            for key, dataset in group["obs"].items() if "obs" in group else []:
                if dataset.ndim >= 3 and not images:  # [T, H, W, C] images and depth maps
                    continue
                obs[key] = dataset[()]
            out.append(
                Demo(
                    actions=np.asarray(group["actions"][()], dtype=np.float32),
                    obs=obs,
                    rewards=group["rewards"][()] if "rewards" in group else None,
                    dones=group["dones"][()] if "dones" in group else None,
                    states=group["states"][()] if "states" in group else None,
                    attrs={k: _attr(v) for k, v in group.attrs.items()},
                    name=name,
                    executed_actions=group["executed_actions"][()] if "executed_actions" in group else None,
                )
            )
        attrs = {k: _attr(v) for k, v in data.attrs.items()}
        mask = {}
        if "mask" in f:
            for key, dataset in f["mask"].items():
                mask[key] = [m.decode() if isinstance(m, bytes) else str(m) for m in dataset[()]]
    if not out:
        raise DemoError(f"{path}: the 'data' group holds no demonstrations")
    return DemoSet(demos=out, attrs=attrs, mask=mask, path=path)

"""A LIBERO scene as its privileged state describes it: object poses and region sites (keys
documented in `sim_worker.privileged`), with their geometry (world bounding boxes) and LIBERO's
`On`/`In` resting checks (`subgoal_satisfied`).

Two readers share it, so that they judge a placement alike: the scripted expert's phase logic
(`services/backends/scripted/`) and the simulation worker's failure facts (`sim_worker/oracle.py`).
It sits here, below both, because it reads only the privileged state (a dict of arrays) and
needs neither the simulator nor the expert.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import numpy as np

from agentic_exec.rotations import quat_to_mat
from agentic_exec.task_goals import PlaceGoal

# Quaternions everywhere are (x, y, z, w), as in the observation.
_CORNER_SIGNS = np.array([[sx, sy, sz] for sx in (0, 1) for sy in (0, 1) for sz in (0, 1)], dtype=float)


class SceneError(KeyError):
    """The privileged state lacks an entry a reader needs."""


@dataclass(frozen=True)
class Body:
    """An object or fixture: pose plus its body-frame collision box (min xyz, max xyz)."""

    name: str
    pos: np.ndarray
    rot: np.ndarray
    bbox: np.ndarray

    @cached_property
    def corners(self) -> np.ndarray:
        """The 8 corners of the body-frame box, in the world."""
        lo, hi = self.bbox[:3], self.bbox[3:]
        local = lo + _CORNER_SIGNS * (hi - lo)
        return self.pos + local @ self.rot.T

    @property
    def lo(self) -> np.ndarray:
        """World axis-aligned box, lower corner."""
        return self.corners.min(axis=0)

    @property
    def hi(self) -> np.ndarray:
        return self.corners.max(axis=0)

    @property
    def center(self) -> np.ndarray:
        """World centre of the collision box (not the body origin)."""
        return self.pos + self.rot @ ((self.bbox[:3] + self.bbox[3:]) / 2)

    @property
    def bottom(self) -> float:
        return float(self.lo[2])

    @property
    def top(self) -> float:
        return float(self.hi[2])

    def horizontal_axes(self) -> list[tuple[np.ndarray, float]]:
        """The body's two most horizontal box axes as (unit xy direction, half extent)."""
        half = (self.bbox[3:] - self.bbox[:3]) / 2
        axes = []
        for k in range(3):
            direction = self.rot[:, k]
            axes.append((np.linalg.norm(direction[:2]), k, direction))
        axes.sort(key=lambda item: -item[0])
        out = []
        for _, k, direction in axes[:2]:
            xy = direction[:2] / max(np.linalg.norm(direction[:2]), 1e-9)
            out.append((xy, float(half[k])))
        return out


@dataclass(frozen=True)
class Site:
    """A region site: pose and half-extent, as LIBERO's region checks use them."""

    name: str
    pos: np.ndarray
    rot: np.ndarray
    size: np.ndarray

    @property
    def top(self) -> float:
        return float(self.pos[2] + abs(self.rot @ self.size)[2])

    @property
    def bottom(self) -> float:
        return float(self.pos[2] - abs(self.rot @ self.size)[2])


class Scene:
    """Typed access to one step's privileged state."""

    def __init__(self, privileged: dict[str, np.ndarray]):
        self._raw = privileged
        self.body_names = sorted({key[: -len("/bbox")] for key in privileged if key.endswith("/bbox")})

    @property
    def raw(self) -> dict[str, np.ndarray]:
        """The privileged state as received (for the articulated-joint entries, `joints.py`)."""
        return self._raw

    @property
    def robot_base(self) -> np.ndarray | None:
        """The robot base position, when the privileged state has it."""
        base = self._raw.get("robot0_base/pos")
        return None if base is None else np.asarray(base, dtype=float)

    def body(self, name: str) -> Body:
        try:
            return Body(
                name,
                np.asarray(self._raw[f"{name}/pos"], dtype=float),
                quat_to_mat(self._raw[f"{name}/quat"]),
                np.asarray(self._raw[f"{name}/bbox"], dtype=float),
            )
        except KeyError as error:
            raise SceneError(f"privileged state lacks {error.args[0]!r} (has {len(self._raw)} keys)") from None

    def site(self, name: str) -> Site:
        try:
            return Site(
                name,
                np.asarray(self._raw[f"{name}/pos"], dtype=float),
                quat_to_mat(self._raw[f"{name}/quat"]),
                np.asarray(self._raw[f"{name}/size"], dtype=float),
            )
        except KeyError as error:
            raise SceneError(f"privileged state lacks {error.args[0]!r} (has {len(self._raw)} keys)") from None

    def bodies(self, exclude: set[str] = frozenset()) -> list[Body]:
        return [self.body(name) for name in self.body_names if name not in exclude]

    def part_bodies(self) -> list[Body]:
        """The moving parts (`moving_parts`) as axis-aligned Bodies, for clearance checks."""
        bodies = []
        for k, box in enumerate(self.moving_parts()):
            center, half = (box[:3] + box[3:]) / 2, (box[3:] - box[:3]) / 2
            bodies.append(Body(f"part_{k}", center, np.eye(3), np.concatenate([-half, half])))
        return bodies

    def moving_parts(self, exclude: set[str] = frozenset()) -> list[np.ndarray]:
        """World boxes (min xyz, max xyz) of the articulated parts as they stand now (an open
        drawer juts out of its cabinet's body box, which was measured closed)."""
        boxes = []
        for key, value in self._raw.items():
            if key.endswith("/joint_parts") and key[: -len("/joint_parts")] not in exclude:
                boxes.extend(np.asarray(value, dtype=float).reshape(-1, 6))
        return boxes


def subgoal_satisfied(scene: Scene, goal: PlaceGoal) -> bool:
    """Whether `goal` looks achieved, by LIBERO's geometric tests without the contact test.

    On(obj, body): obj centre within 3 cm of the body's in xy and resting on it;
    On(obj, site): obj in the column above the site, as `SiteObject.under`;
    In(obj, site): obj origin inside the site box, as `SiteObject.in_box`.
    """
    obj = scene.body(goal.obj)
    if not goal.target_is_site:
        target = scene.body(goal.target)
        close = np.linalg.norm(obj.pos[:2] - target.pos[:2]) < 0.03
        resting = obj.pos[2] >= target.pos[2] and obj.bottom - target.top < 0.006
        return bool(close and resting)
    site = scene.site(goal.target)
    if goal.relation == "in":
        half = np.abs(site.rot @ site.size)
        lower = site.pos - half - np.array([0.0, 0.0, 0.01])
        return bool(np.all(obj.pos > lower) and np.all(obj.pos < site.pos + half))
    delta = site.rot @ (obj.pos - site.pos)
    return bool(site.size[2] - 0.005 < delta[2] < site.size[2] + 0.10 and np.all(np.abs(delta[:2]) < site.size[:2]))

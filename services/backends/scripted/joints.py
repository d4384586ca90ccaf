"""Articulated fixtures as the scripted expert sees them: the `Open`/`Close`/`Turnon`/`Turnoff`
tests that mirror LIBERO's predicates, and one joint's state (position, axis, handle) read from
the privileged state.

LIBERO tests a joint position against per-category ranges (libero/envs/objects/
articulated_objects.py); `agentic_exec.task_goals.ARTICULATED` copies the thresholds it compares
with, per fixture category. `Open` holds
when any of the target's joints is open, `Close` when all are closed, `Turnon` when any is on,
`Turnoff` when all are off (`ObjectState` / `SiteObjectState` in LIBERO). A region target
(`wooden_cabinet_1_middle_region`) tests the joints its site lists (`<site>/joint_index`); a
fixture target (`microwave_1`) tests all of the fixture's joints.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from agentic_exec.task_goals import ARTICULATED

#: How far past LIBERO's threshold the expert drives a joint before it lets go (m or rad),
#: so that a little spring-back or a release jolt does not undo the goal.
MARGIN = {"slide": 0.012, "hinge": 0.15, "knob": 0.3}


class JointStateError(KeyError):
    """The privileged state lacks an articulated fixture's joint entries."""


@dataclass(frozen=True)
class JointState:
    """One joint of an articulated fixture, this step.

    `position` in m (slide) or rad (hinge); `axis`/`anchor` in the world; `handle` and `part`
    are world boxes (min xyz, max xyz) of the part's handle and of the whole moved part;
    `open_sign`, `open_at`, `closed_at` from ARTICULATED.
    """

    fixture: str
    index: int
    position: float
    hinge: bool
    axis: np.ndarray
    anchor: np.ndarray
    handle: np.ndarray
    part: np.ndarray
    limits: np.ndarray
    open_sign: int
    open_at: float
    closed_at: float

    @property
    def handle_center(self) -> np.ndarray:
        return (self.handle[:3] + self.handle[3:]) / 2

    def is_open(self, margin: float = 0.0) -> bool:
        """LIBERO's open (or on) test, `margin` further in the opening direction."""
        return bool(self.open_sign * (self.position - self.open_at) > margin)

    def is_closed(self, margin: float = 0.0) -> bool:
        """LIBERO's closed (or off) test, `margin` further in the closing direction."""
        return bool(self.open_sign * (self.closed_at - self.position) > margin)

    def motion(self, point: np.ndarray, sign: int) -> np.ndarray:
        """Unit world direction a point on the part moves when the joint moves by `sign`
        (+1: towards open). Horizontal for LIBERO's vertical hinges and slides."""
        direction = self.axis * sign * self.open_sign
        if self.hinge:  # tangent of the arc around the hinge line
            direction = np.cross(self.axis, point - self.anchor) * sign * self.open_sign
        direction = np.asarray(direction, dtype=float).copy()
        direction[2] = 0.0
        return direction / max(float(np.linalg.norm(direction)), 1e-9)


def joint_states(raw: dict[str, np.ndarray], target: str, fixture: str, category: str) -> list[JointState]:
    """The joints LIBERO tests for `target` (a fixture or one of its regions)."""
    try:
        positions = np.asarray(raw[f"{fixture}/joints"], dtype=float)
        axes = np.asarray(raw[f"{fixture}/joint_axes"], dtype=float).reshape(-1, 3)
        anchors = np.asarray(raw[f"{fixture}/joint_anchors"], dtype=float).reshape(-1, 3)
        handles = np.asarray(raw[f"{fixture}/joint_handles"], dtype=float).reshape(-1, 6)
        parts = np.asarray(raw[f"{fixture}/joint_parts"], dtype=float).reshape(-1, 6)
        hinge = np.asarray(raw[f"{fixture}/joint_hinge"], dtype=float).reshape(-1)
        limits = np.asarray(raw[f"{fixture}/joint_ranges"], dtype=float).reshape(-1, 2)
    except KeyError as error:
        raise JointStateError(f"privileged state lacks {error.args[0]!r} (articulated fixture {fixture})") from None
    indices = range(len(positions))
    if target != fixture and f"{target}/joint_index" in raw:
        indices = [int(k) for k in np.asarray(raw[f"{target}/joint_index"]).reshape(-1)]
    sign, open_at, closed_at = ARTICULATED[category]
    return [
        JointState(
            fixture,
            k,
            float(positions[k]),
            bool(hinge[k] > 0.5),
            axes[k],
            anchors[k],
            handles[k],
            parts[k],
            limits[k],
            sign,
            open_at,
            closed_at,
        )
        for k in indices
    ]


def relation_holds(relation: str, joints: list[JointState], margin: float = 0.0) -> bool:
    """LIBERO's predicate over a target's joints (see the module docstring)."""
    if relation in ("open", "turnon"):
        return any(joint.is_open(margin) for joint in joints)
    return all(joint.is_closed(margin) for joint in joints)


def acting_joint(relation: str, joints: list[JointState]) -> JointState:
    """The joint to move: the first one for opening, the first one not yet closed for closing."""
    if relation in ("close", "turnoff"):
        pending = [joint for joint in joints if not joint.is_closed()]
        return pending[0] if pending else joints[0]
    return joints[0]

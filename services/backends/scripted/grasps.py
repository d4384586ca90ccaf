"""Grasp strategies per object kind, from the object's pose and collision box.

A grasp is where the end effector (the grip site between the finger pads) should be when
the fingers close, and the horizontal direction along which the fingers close. Two
strategies cover LIBERO's movable objects:

- RIM (bowls, ramekins, mugs, cups, plates): a point on the rim wall 1.5 cm below its top,
  fingers closing radially so they pinch the wall. The side of the rim is chosen once per
  plan: the one where the hand has most room.
- BODY (boxes, cans, bottles, cartons, books ...): the body's centre, fingers closing across
  its narrower horizontal axis, turned by up to 45 degrees when a neighbour is in the hand's
  way; tall objects are held 3 cm below their top (the fingers are short) and flat ones as
  low as the fingertips allow.

- HANDLE (moka pots): the pot is wider than the open fingers, so its handle, which sticks out
  along the body's +y axis, is pinched across its thin side (the body's x axis).

Either way the choice (`angle`) is made once per plan by `choose_grasp_angle` and the grasp
itself is recomputed every step from the object's current pose (closed loop).
"""

from __future__ import annotations

import enum
from dataclasses import dataclass

import numpy as np

from agentic_exec.scene import Body

#: Panda finger pads open to 7.8 cm; leave a margin for approach errors.
MAX_WIDTH = 0.07
#: Fingertips reach 1.1 cm below the grip site; keep them just off the support.
FINGERTIP_DEPTH = 0.011
#: Rim grasp: pads this far below the rim top.
RIM_DEPTH = 0.015
#: How far below an object's top the pads may go before the hand touches it.
BODY_DEPTH = 0.03
# The hand's footprint around the grip site (m): along the closing axis, across it, and the
# height of its underside; and the fingers' reach along the closing axis and underside.
HAND_HALF_LENGTH, HAND_HALF_WIDTH, HAND_BOTTOM = 0.105, 0.035, 0.024
FINGER_INNER, FINGER_OUTER, FINGER_HALF_WIDTH, FINGER_BOTTOM = 0.032, 0.068, 0.013, -0.013

_RIM_WORDS = ("bowl", "ramekin", "mug", "plate", "cup")
#: Rim sides tried, as world angles, in order of preference on ties (towards the robot first).
_RIM_ANGLES = np.deg2rad([180, 90, -90, 135, -135, 0, 45, -45])
#: Grasp points nearer the robot base than this (xy, m) fold the arm to its elbow limit.
MIN_REACH = 0.45
#: Turns of the closing axis tried for BODY grasps, in order of preference.
_BODY_ANGLES = np.deg2rad([0, 15, -15, 30, -30, 45, -45, 90])


class GraspKind(enum.Enum):
    RIM = "rim"
    BODY = "body"
    HANDLE = "handle"


_HANDLE_WORDS = ("moka_pot",)
#: HANDLE grasp: the grip point's distance in from the body's +y end and down from its top.
HANDLE_IN, HANDLE_DOWN = 0.017, 0.035


def grasp_kind(category: str) -> GraspKind:
    """The strategy for a BDDL object category (e.g. "akita_black_bowl" -> RIM)."""
    if any(word in category for word in _HANDLE_WORDS):
        return GraspKind.HANDLE
    return GraspKind.RIM if any(word in category for word in _RIM_WORDS) else GraspKind.BODY


@dataclass(frozen=True)
class Grasp:
    """Where to close the fingers: grip-site position, closing direction (unit xy) and the
    object's width along it."""

    point: np.ndarray
    closing_xy: np.ndarray
    width: float

    @property
    def yaw(self) -> float:
        """Gripper yaw about world z that makes the fingers close along `closing_xy`.

        At yaw 0 (the LIBERO home orientation, gripper pointing down) the fingers close
        along world y; the result is wrapped to [-pi/2, pi/2) since the gripper is symmetric.
        """
        yaw = np.arctan2(-self.closing_xy[0], self.closing_xy[1])
        return float((yaw + np.pi / 2) % np.pi - np.pi / 2)


def plan_grasp(kind: GraspKind, obj: Body, angle: float = 0.0) -> Grasp:
    """The grasp for `obj` in its current pose.

    `angle` is the plan's choice: for RIM the world angle of the rim side (0 = +x), for BODY
    the turn of the closing axis away from the object's narrower horizontal axis.
    """
    if kind is GraspKind.RIM:
        return _rim_grasp(obj, angle)
    if kind is GraspKind.HANDLE:
        lo, hi = obj.bbox[:3], obj.bbox[3:]
        local = np.array([(lo[0] + hi[0]) / 2, hi[1] - HANDLE_IN, hi[2] - HANDLE_DOWN])
        closing = obj.rot[:2, 0] / max(float(np.linalg.norm(obj.rot[:2, 0])), 1e-9)
        return Grasp(point=obj.pos + obj.rot @ local, closing_xy=closing, width=0.013)
    (axis_a, half_a), (axis_b, half_b) = obj.horizontal_axes()
    if half_a > half_b:
        (axis_a, half_a), (axis_b, half_b) = (axis_b, half_b), (axis_a, half_a)
    c, s = np.cos(angle), np.sin(angle)
    closing = np.array([c * axis_a[0] - s * axis_a[1], s * axis_a[0] + c * axis_a[1]])
    width = 2 * (half_a * abs(closing @ axis_a) + half_b * abs(closing @ axis_b))
    center = obj.center
    z = max(center[2], obj.top - BODY_DEPTH, obj.bottom + FINGERTIP_DEPTH + 0.003)
    return Grasp(point=np.array([center[0], center[1], z]), closing_xy=closing, width=float(width))


def choose_grasp_angle(kind: GraspKind, obj: Body, others: list[Body], robot_base: np.ndarray | None = None) -> float:
    """The grasp `angle` with the most room for the hand and fingers among `others`.

    Clearance counts up to 3 cm; ties go to the earlier candidate. BODY candidates wider
    than the fingers open are skipped; grasp points within MIN_REACH of `robot_base` lose by
    how much nearer they are. What the object stands on is not an obstacle.
    """
    if kind is GraspKind.HANDLE:
        return 0.0  # one handle, one way to hold it
    candidates = _RIM_ANGLES if kind is GraspKind.RIM else _BODY_ANGLES
    others = [other for other in others if not _supports(other, obj)]
    best, best_clearance = float(candidates[0]), -np.inf
    for angle in candidates:
        grasp = plan_grasp(kind, obj, float(angle))
        if kind is GraspKind.BODY and grasp.width > MAX_WIDTH:
            continue
        clearance = min(hand_clearance(grasp, others), 0.03)
        if robot_base is not None:  # too near the base outweighs any clearance
            clearance -= 2.0 * max(0.0, MIN_REACH - float(np.linalg.norm(grasp.point[:2] - robot_base[:2])))
        if clearance > best_clearance + 1e-4:
            best, best_clearance = float(angle), clearance
    return best


def hand_clearance(grasp: Grasp, others: list[Body]) -> float:
    """Smallest xy gap (m) between the hand or open fingers at `grasp` and another body
    tall enough to touch them; 0 when they overlap, 1 when nothing is near."""
    u = grasp.closing_xy
    v = np.array([-u[1], u[0]])
    center, z = grasp.point[:2], grasp.point[2]
    along_hand = np.linspace(-HAND_HALF_LENGTH, HAND_HALF_LENGTH, 9)
    across_hand = np.linspace(-HAND_HALF_WIDTH, HAND_HALF_WIDTH, 3)
    hand = center + along_hand[:, None, None] * u + across_hand[None, :, None] * v
    along_finger = np.concatenate([np.linspace(FINGER_INNER, FINGER_OUTER, 3)] * 2) * np.repeat([1, -1], 3)
    across_finger = np.array([-FINGER_HALF_WIDTH, FINGER_HALF_WIDTH])
    fingers = center + along_finger[:, None, None] * u + across_finger[None, :, None] * v
    clearance = 1.0
    for other in others:
        if other.top > z + HAND_BOTTOM:
            clearance = min(clearance, _distance_to_box(hand.reshape(-1, 2), other))
        elif other.top > z + FINGER_BOTTOM:
            clearance = min(clearance, _distance_to_box(fingers.reshape(-1, 2), other))
    return clearance


def _rim_grasp(obj: Body, angle: float) -> Grasp:
    side = np.array([np.cos(angle), np.sin(angle), 0.0])
    # Work in the body frame so a tilted bowl is pinched where its rim really is.
    local_side = obj.rot.T @ side
    local_side[2] = 0.0
    local_side /= max(np.linalg.norm(local_side), 1e-9)
    lo, hi = obj.bbox[:3], obj.bbox[3:]
    radius = float(np.sort((hi - lo) / 2)[1] - 0.005)  # pads pinch the wall ~5 mm inside
    local = np.array([*((lo[:2] + hi[:2]) / 2 + local_side[:2] * radius), hi[2] - RIM_DEPTH])
    point = obj.pos + obj.rot @ local
    point[2] = max(point[2], obj.bottom + FINGERTIP_DEPTH + 0.004)
    closing = (obj.rot @ local_side)[:2]
    closing /= max(np.linalg.norm(closing), 1e-9)
    return Grasp(point=point, closing_xy=closing, width=0.01)


def _supports(other: Body, obj: Body) -> bool:
    """Whether `obj` stands on `other`: its centre is over other's footprint and other's
    top is below obj's centre."""
    center = obj.center
    inside = np.all(center[:2] >= other.lo[:2]) and np.all(center[:2] <= other.hi[:2])
    return bool(inside and other.top < center[2])


def _distance_to_box(points: np.ndarray, other: Body) -> float:
    """Smallest xy distance from `points` [n, 2] to another body's world footprint."""
    lo, hi = other.lo[:2], other.hi[:2]
    gap = np.maximum(np.maximum(lo - points, points - hi), 0.0)
    return float(np.min(np.linalg.norm(gap, axis=1)))

"""The expert's phase logic: from the state it finds to a phase and an end-effector target.

`decide` is a pure function of one step's percept (end-effector pose, finger width and its
change since the previous step), the scene (privileged object poses) and the current plan
(subgoal, rim side, noise draw). It never looks at elapsed time, so after a rollback to any
earlier pose the expert carries on from wherever the robot is.

Pick and place, as decided each step:

    fingers open, not at the grasp  -> APPROACH (rise to a safe height, then move above it)
    fingers open, above the grasp   -> DESCEND, then CLOSE at the grasp point
    fingers closing at the grasp    -> CLOSE
    fingers still, object in hand   -> LIFT, TRANSPORT over the target, LOWER, RELEASE
    fingers opening                 -> RELEASE (over the target) or REOPEN
    fingers closed on nothing       -> REOPEN (open in place, then approach again)
    subgoal achieved, fingers open  -> next subgoal, or RETREAT when all are done

Articulated subgoals (Open, Close, Turnon, Turnoff) are decided by `articulated.py` with
the same contract; `active_subgoal` picks which subgoal is worked on. `control.py` turns the
Decision into an OSC_POSE action.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass, field

import numpy as np

from agentic_exec.scene import Body, Scene, subgoal_satisfied
from agentic_exec.task_goals import JointGoal, PlaceGoal, TaskGoal

from .grasps import Grasp, grasp_kind, plan_grasp
from .noise import NoiseDraw

#: Finger width (m) above which the gripper counts as open; fully open is about 0.078.
OPEN_WIDTH = 0.07
#: Width change per step (m) below which the fingers count as still.
STILL_WIDTH = 0.0015
#: End-effector clearance (m) over obstacles when moving sideways.
CLEARANCE = 0.06
#: Clearance (m) of the object's bottom over obstacles and the target while carried.
CARRY_CLEARANCE = 0.05
#: Spacing (m) of objects put on one shared region (a moka pot's body is 8.2 cm wide).
SLOT_SPACING = 0.09


class Phase(enum.IntEnum):
    """Phases in the order a successful pick and place goes through them (the rank)."""

    REOPEN = 0
    APPROACH = 1
    DESCEND = 2
    CLOSE = 3
    LIFT = 4
    TRANSPORT = 5
    LOWER = 6
    RELEASE = 7
    RETREAT = 8
    # Articulated-object primitives (`articulated.py`); they rank above CLOSE, so falling
    # back from them to reaching counts as a regression (a re-plan), like losing a grasp.
    PULL = 9
    PUSH = 10
    TURN = 11


@dataclass(frozen=True)
class Percept:
    """The proprioceptive part of one step: grip-site position, rotation, finger width, and
    the width and height changes since the previous step (None when unknown, e.g. right
    after a rollback; the width change then counts as 0)."""

    eef_pos: np.ndarray
    eef_rot: np.ndarray
    width: float
    width_change: float = 0.0
    height_change: float | None = None
    #: Joint 7 position (rad), to keep wrist turns within its range; None if unknown.
    wrist: float | None = None

    @property
    def yaw(self) -> float:
        """Yaw about world z, 0 in LIBERO's home orientation (gripper pointing down)."""
        return float(np.arctan2(self.eef_rot[1, 0], self.eef_rot[0, 0]))


@dataclass
class Plan:
    """What stays fixed during one attempt: the subgoal, the grasp angle (rim side or turn
    of the closing axis, see `grasps.plan_grasp`) and the noise draw."""

    subgoal: int
    noise: NoiseDraw = field(default_factory=NoiseDraw)
    grasp_angle: float = 0.0


@dataclass(frozen=True)
class Decision:
    """The phase and what to do: grip-site target, gripper yaw target (None: keep the
    current yaw), gripper command (-1 open, +1 close), the speed limit in [0, 1] and an
    optional tilt."""

    phase: Phase
    subgoal: int
    target: np.ndarray
    yaw: float | None
    gripper: float
    speed: float = 1.0
    #: Tilt of the gripper away from pointing straight down, as a world rotation vector
    #: applied after the yaw (None: straight down); pushes lean the fingers into the push.
    tilt: np.ndarray | None = None


def active_subgoal(scene: Scene, goal: TaskGoal, percept: Percept, current: int | None = None) -> int | None:
    """Index of the subgoal to work on: the one whose object is in the hand, else the first
    not yet achieved; None when all are achieved.

    An articulated subgoal (`JointGoal`) counts as achieved by LIBERO's test, except the
    `current` one (the plan's), which is worked on until the expert's margin past it; a
    precondition (an `Open` before an `In`) is pending only while the subgoal it enables is.
    """
    from .articulated import joint_goal_done  # articulated builds on this module

    def achieved(k: int) -> bool:
        sub = goal.subgoals[k]
        if isinstance(sub, JointGoal):
            if sub.precondition_of is not None and achieved(sub.precondition_of):
                return True
            return joint_goal_done(scene, goal, sub, with_margin=k == current, percept=percept)
        return subgoal_satisfied(scene, sub)

    pending = [k for k in range(len(goal.subgoals)) if not achieved(k)]
    for k in pending:
        sub = goal.subgoals[k]
        if isinstance(sub, PlaceGoal) and object_in_hand(scene.body(sub.obj), percept):
            return k
    return pending[0] if pending else None


def finished(percept: Percept) -> Decision:
    """All subgoals achieved: let go where the hand is, then back off upwards."""
    if percept.width < OPEN_WIDTH:
        return Decision(Phase.RELEASE, -1, percept.eef_pos.copy(), None, -1.0, speed=0.0)
    return Decision(Phase.RETREAT, -1, percept.eef_pos + np.array([0.0, 0.0, 0.05]), None, -1.0, speed=0.5)


def object_in_hand(obj: Body, percept: Percept, margin: float = 0.015) -> bool:
    """Whether the grip site is inside the object's world box (grown by `margin`)."""
    return bool(np.all(percept.eef_pos > obj.lo - margin) and np.all(percept.eef_pos < obj.hi + margin))


def noisy_grasp(scene: Scene, goal: TaskGoal, plan: Plan) -> tuple[Grasp, float]:
    """The grasp the expert believes in for the plan's subgoal, and its yaw."""
    sub = goal.subgoals[plan.subgoal]
    obj = scene.body(sub.obj)
    grasp = plan_grasp(grasp_kind(goal.categories.get(sub.obj, sub.obj)), obj, plan.grasp_angle)
    point = grasp.point + plan.noise.grasp_offset
    return Grasp(point, grasp.closing_xy, grasp.width), grasp.yaw + plan.noise.grasp_yaw


def decide(percept: Percept, scene: Scene, goal: TaskGoal, plan: Plan) -> Decision:
    """The phase for this step and its end-effector target (see the module docstring);
    articulated subgoals are decided by `articulated.decide_joint`."""
    p = percept.eef_pos
    sub = goal.subgoals[plan.subgoal]
    if isinstance(sub, JointGoal):
        from .articulated import decide_joint

        return decide_joint(percept, scene, goal, plan)
    obj = scene.body(sub.obj)
    in_hand = object_in_hand(obj, percept)
    closed = percept.width < OPEN_WIDTH

    def stay(phase: Phase, gripper: float) -> Decision:
        return Decision(phase, plan.subgoal, p.copy(), None, gripper, speed=0.0)

    if subgoal_satisfied(scene, sub) and not (closed and in_hand and abs(percept.width_change) < STILL_WIDTH):
        if closed:
            return stay(Phase.RELEASE, -1.0)
        return Decision(Phase.RETREAT, plan.subgoal, p + np.array([0.0, 0.0, 0.05]), None, -1.0, speed=0.5)

    if closed:
        if percept.width_change > STILL_WIDTH / 3:  # opening: finish it where we are
            return stay(Phase.RELEASE if in_hand else Phase.REOPEN, -1.0)
        grasp, yaw = noisy_grasp(scene, goal, plan)
        at_grasp = np.linalg.norm(p[:2] - grasp.point[:2]) < 0.025 and abs(p[2] - grasp.point[2]) < 0.025
        closing = percept.width_change < -STILL_WIDTH / 3
        if (closing and at_grasp) or (in_hand and percept.width_change < -STILL_WIDTH):
            return stay(Phase.CLOSE, 1.0)
        if in_hand and percept.width > 0.001:
            return _carry(percept, scene, sub, obj, plan, place_slot(goal, plan.subgoal))
        return stay(Phase.REOPEN, -1.0)

    return _reach(percept, scene, goal, plan, obj)


def _reach(percept: Percept, scene: Scene, goal: TaskGoal, plan: Plan, obj: Body) -> Decision:
    """Fingers open: go to the grasp point from above and close there."""
    p = percept.eef_pos
    grasp, yaw = noisy_grasp(scene, goal, plan)
    safe_z = max(obstacle_top(scene, p[:2], grasp.point[:2], exclude=set()) + CLEARANCE, grasp.point[2] + 0.08)
    xy_error = float(np.linalg.norm(p[:2] - grasp.point[:2]))
    descending = p[2] < safe_z - 0.02
    if xy_error < 0.006 or (descending and xy_error < 0.015):
        if p[2] - grasp.point[2] > 0.012:
            target = np.array([*grasp.point[:2], grasp.point[2]])
            speed = 1.0 if p[2] - grasp.point[2] > 0.06 else 0.4
            return Decision(Phase.DESCEND, plan.subgoal, target, yaw, -1.0, speed=speed)
        return Decision(Phase.CLOSE, plan.subgoal, grasp.point.copy(), yaw, 1.0, speed=0.3)
    if descending:  # low and off to the side: rise first, correcting xy only when close
        xy = grasp.point[:2] if xy_error < 0.03 else p[:2]
        return Decision(Phase.APPROACH, plan.subgoal, np.array([*xy, safe_z]), yaw, -1.0, speed=0.6)
    return Decision(Phase.APPROACH, plan.subgoal, np.array([*grasp.point[:2], safe_z]), yaw, -1.0)


def place_slot(goal: TaskGoal, k: int) -> np.ndarray:
    """World xy offset of subgoal k's place point from its target's centre: zero, except when
    several `On` subgoals share one region (both moka pots on the stove's cook region); they
    then stand side by side along world x, SLOT_SPACING apart, in subgoal order."""
    sub = goal.subgoals[k]
    shared = [
        j
        for j, other in enumerate(goal.subgoals)
        if isinstance(other, PlaceGoal) and other.relation == "on" and other.target_is_site
        if other.target == sub.target
    ]
    if len(shared) < 2:
        return np.zeros(2)
    return np.array([(shared.index(k) - (len(shared) - 1) / 2) * SLOT_SPACING, 0.0])


def target_point(scene: Scene, goal: PlaceGoal) -> tuple[np.ndarray, float, float]:
    """(xy the object's origin should reach, support height, xy tolerance) for a subgoal.

    The support height is where the object's bottom comes to rest: the target's top for
    On, the region's floor for In.
    """
    if not goal.target_is_site:
        target = scene.body(goal.target)
        return target.pos[:2].copy(), target.top, 0.008
    site = scene.site(goal.target)
    half = np.abs(site.rot @ site.size)
    if goal.relation == "in":
        return site.pos[:2].copy(), site.bottom, float(max(0.006, min(half[0], half[1]) * 0.3))
    # On a fixture's region (a stove's burner, a cabinet's top): the object rests on the
    # fixture, whose top may stand above the site's own box.
    support = site.top
    parents = [name for name in scene.body_names if goal.target.startswith(name + "_")]
    if parents:
        support = max(support, scene.body(max(parents, key=len)).top)
    return site.pos[:2].copy(), support, float(max(0.006, min(site.size[0], site.size[1]) * 0.3))


def _carry(percept: Percept, scene: Scene, sub: PlaceGoal, obj: Body, plan: Plan, slot: np.ndarray) -> Decision:
    """Object in hand: lift, carry over the target (plus its slot offset), lower and release."""
    p = percept.eef_pos
    goal_xy, support, tolerance = target_point(scene, sub)
    goal_xy = goal_xy + slot + plan.noise.place_offset
    hand_offset = obj.pos[:2] - p[:2]  # measured, so a sloppy grasp is compensated
    xy_error = float(np.linalg.norm(obj.pos[:2] - goal_xy))
    carry_bottom = max(obstacle_top(scene, obj.pos[:2], goal_xy, exclude={sub.obj}), support) + CARRY_CLEARANCE
    release_bottom = support + (0.01 if sub.relation == "on" else 0.03)
    lowering = obj.bottom < carry_bottom - 0.025  # below the carry height, with hysteresis
    eef_xy = goal_xy - hand_offset
    # Set down on something higher than expected: the hand stopped sinking near the target.
    stalled = (
        percept.height_change is not None and abs(percept.height_change) < 0.0005 and obj.bottom < release_bottom + 0.03
    )
    if xy_error < tolerance or (lowering and xy_error < 2.5 * tolerance):
        if obj.bottom > release_bottom + 0.005 and not stalled:
            target = np.array([*eef_xy, p[2] + release_bottom - obj.bottom])
            speed = 0.8 if obj.bottom - release_bottom > 0.05 else 0.35
            return Decision(Phase.LOWER, plan.subgoal, target, None, 1.0, speed=speed)
        return Decision(Phase.RELEASE, plan.subgoal, p.copy(), None, -1.0, speed=0.0)
    if lowering:
        return Decision(Phase.LIFT, plan.subgoal, np.array([*p[:2], p[2] + carry_bottom - obj.bottom]), None, 1.0, 0.6)
    target = np.array([*eef_xy, p[2] + max(0.0, carry_bottom - obj.bottom)])
    return Decision(Phase.TRANSPORT, plan.subgoal, target, None, 1.0, speed=1.0)


def obstacle_top(scene: Scene, start: np.ndarray, end: np.ndarray, exclude: set[str], margin: float = 0.05) -> float:
    """The highest top among bodies and moving parts (drawers, doors) whose footprint comes
    within `margin` of the segment start-end (tables and floors are not obstacles); -inf
    when none."""
    samples = start + np.linspace(0.0, 1.0, 12)[:, None] * (end - start)
    top = -np.inf
    for body in scene.bodies(exclude):
        if "table" in body.name or "floor" in body.name:
            continue
        lo, hi = body.lo[:2] - margin, body.hi[:2] + margin
        if np.any(np.all((samples >= lo) & (samples <= hi), axis=1)):
            top = max(top, body.top)
    for box in scene.moving_parts(exclude):
        lo, hi = box[:2] - margin, box[3:5] + margin
        if np.any(np.all((samples >= lo) & (samples <= hi), axis=1)):
            top = max(top, float(box[5]))
    return top

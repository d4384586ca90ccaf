"""The expert's articulated-object primitives: pull a handle, push a door or drawer shut, turn
a knob. Like `phases.decide`, `decide_joint` is a pure function of one step's percept, the
scene (joint positions, axes and handles from the privileged state, see `joints.py`) and
the plan; it never looks at elapsed time.

    PULL (Open a drawer or door): hand leaning nearly level into the fixture, fingers
        pre-shaped to the handle -> APPROACH in front of it, DESCEND to its height and move
        in, CLOSE above and below it; holding it -> PULL along the part's motion (the slide
        axis, or the tangent of the door's arc) until the joint is MARGIN past LIBERO's open
        threshold; RELEASE to the pre-shape only, then lift off. Closed on nothing -> REOPEN.
    PUSH (Close): fingers closed into a pusher -> APPROACH above a point just behind the
        handle's back face (seen from where it must go), DESCEND to handle height, PUSH along
        the closing motion, the contact point re-read every step, until closed; RELEASE.
    TURN (Turnon / Turnoff a knob): grasp the knob across its lever, then TURN the wrist
        about the knob's axis until the knob is MARGIN past the on (off) threshold; RELEASE.

Perception noise (`noise.py`) applies with the plan's draw: the grasp offset moves the
handle (or knob) point, the grasp-yaw offset turns the believed motion direction and the
closing axis about z.
"""

from __future__ import annotations

import numpy as np

from agentic_exec.task_goals import KNOBS, JointGoal, TaskGoal

from .grasps import Grasp
from .joints import MARGIN, JointState, acting_joint, joint_states, relation_holds
from .phases import CLEARANCE, OPEN_WIDTH, STILL_WIDTH, Decision, Percept, Phase, Plan, obstacle_top

#: Pusher standoff behind the contact face before a push (m), and the finger half thickness.
PUSH_STANDOFF, FINGER_HALF = 0.05, 0.012
#: Where a door is pushed: this fraction of the way from its hinge to its handle, which
#: lies on the door's outer face for LIBERO's microwave.
HINGE_PUSH_AT = 0.55
#: How far ahead of the hand a pull or push target is put each step (m).
LEAD = 0.04
#: Pushes lean the fingers this far (rad) into the push, so the wrist and forearm stay back,
#: clear of the top of the cabinet or microwave whose front is being pushed.
PUSH_TILT = 0.6
#: Pulls: fingers pre-shaped to the handle plus this (m); the approach starts this far in
#: front of the handle (m); the lean into the fixture (rad): nearly level, so the fingers
#: close above and below the bar and the hand stays in front of the drawer above.
PRESHAPE_MARGIN, APPROACH_OFFSET = 0.007, 0.05
PULL_TILT = 1.35
#: After a pull the hand counts as holding the handle while this near it (m).
RELEASE_DISTANCE = 0.04
#: Knob turn per step at most (rad), and the grip depth below the knob's top (m).
TURN_STEP, KNOB_DEPTH = 0.35, 0.02
#: Knob grip point's distance from the axis along the lever (m).
KNOB_OFFSET = 0.02


def target_joints(scene, goal: TaskGoal, sub: JointGoal) -> list[JointState]:
    """The joints LIBERO tests for the subgoal's target."""
    return joint_states(scene.raw, sub.target, sub.fixture, goal.categories[sub.fixture])


def margin(joint: JointState, relation: str, kind: str) -> float:
    """How far past LIBERO's threshold to drive the joint: MARGIN[kind], but at most half
    the room left to the joint's limit on that side."""
    opening = relation in ("open", "turnon")
    threshold = joint.open_at if opening else joint.closed_at
    towards = joint.open_sign if opening else -joint.open_sign
    limit = joint.limits[1] if towards > 0 else joint.limits[0]
    return float(max(0.0, min(MARGIN[kind], 0.5 * abs(limit - threshold))))


def joint_goal_done(
    scene, goal: TaskGoal, sub: JointGoal, with_margin: bool = False, percept: Percept | None = None
) -> bool:
    """LIBERO's test of the subgoal; `with_margin` also asks for the expert's margin past it
    and, after a pull, for the hand to have let go of the handle (opening the fingers fully
    next to it would push the drawer back in)."""
    joints = target_joints(scene, goal, sub)
    if not with_margin:
        return relation_holds(sub.relation, joints)
    joint = acting_joint(sub.relation, joints)
    kind = _kind(goal, sub, joint)
    if not relation_holds(sub.relation, joints, margin(joint, sub.relation, kind)):
        return False
    return percept is None or kind == "knob" or sub.relation != "open" or not _at_handle(percept, joint)


def _at_handle(percept: Percept, joint: JointState) -> bool:
    """Whether the hand is still at a handle it pulled, fingers not yet open."""
    distance = float(np.linalg.norm(percept.eef_pos - joint.handle_center))
    return percept.width < OPEN_WIDTH and distance < RELEASE_DISTANCE


def decide_joint(percept: Percept, scene, goal: TaskGoal, plan: Plan) -> Decision:
    """The phase for this step and its end-effector target (see the module docstring)."""
    sub = goal.subgoals[plan.subgoal]
    assert isinstance(sub, JointGoal)
    joints = target_joints(scene, goal, sub)
    joint = acting_joint(sub.relation, joints)
    kind = _kind(goal, sub, joint)
    p = percept.eef_pos
    closed = percept.width < OPEN_WIDTH
    if relation_holds(sub.relation, joints, margin(joint, sub.relation, kind)):
        if kind != "knob" and sub.relation == "open" and _at_handle(percept, joint):
            # Let go of a pulled handle: open only to the pre-shape, then lift off it.
            thickness = float(np.abs(joint.handle[3:] - joint.handle[:3]) @ np.abs(joint.axis))
            if percept.width < thickness + PRESHAPE_MARGIN:
                return Decision(Phase.RELEASE, plan.subgoal, p.copy(), None, -1.0, speed=0.0)
            lift = p + np.array([0.0, 0.0, 0.06]) + joint.motion(joint.handle_center, +1) * 0.01
            return Decision(Phase.RETREAT, plan.subgoal, lift, None, 0.0, speed=0.4)
        if closed:
            return Decision(Phase.RELEASE, plan.subgoal, p.copy(), None, -1.0, speed=0.0)
        return Decision(Phase.RETREAT, plan.subgoal, p + np.array([0.0, 0.0, 0.05]), None, -1.0, speed=0.5)
    if kind == "knob":
        return _turn(percept, scene, sub, plan, joint)
    if sub.relation == "close":
        return _push(percept, scene, sub, plan, joint)
    return _pull(percept, scene, sub, plan, joint)


def _kind(goal: TaskGoal, sub: JointGoal, joint: JointState) -> str:
    if goal.categories[sub.fixture] in KNOBS:
        return "knob"
    return "hinge" if joint.hinge else "slide"


def _turned(direction: np.ndarray, angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return np.array([c * direction[0] - s * direction[1], s * direction[0] + c * direction[1], 0.0])


def _reach(percept: Percept, scene, plan: Plan, grasp: Grasp, exclude: set[str]) -> Decision:
    """Fingers open: rise to a safe height, move above the grasp point, descend and close."""
    p = percept.eef_pos
    point = grasp.point
    safe_z = max(obstacle_top(scene, p[:2], point[:2], exclude=exclude) + CLEARANCE, point[2] + 0.08)
    xy_error = float(np.linalg.norm(p[:2] - point[:2]))
    descending = p[2] < safe_z - 0.02
    if xy_error < 0.006 or (descending and xy_error < 0.015):
        if p[2] - point[2] > 0.008:
            speed = 1.0 if p[2] - point[2] > 0.06 else 0.4
            return Decision(Phase.DESCEND, plan.subgoal, point.copy(), grasp.yaw, -1.0, speed=speed)
        return Decision(Phase.CLOSE, plan.subgoal, point.copy(), grasp.yaw, 1.0, speed=0.3)
    if descending:  # low and off to the side: rise first, correcting xy only when close
        xy = point[:2] if xy_error < 0.03 else p[:2]
        return Decision(Phase.APPROACH, plan.subgoal, np.array([*xy, safe_z]), grasp.yaw, -1.0, speed=0.6)
    return Decision(Phase.APPROACH, plan.subgoal, np.array([*point[:2], safe_z]), grasp.yaw, -1.0)


def _holding(percept: Percept, plan: Plan, grasp: Grasp) -> Decision | None:
    """The shared part of the grasping primitives while the fingers are closed: keep closing
    at the grasp, open again when empty or away from it; None when holding it."""
    p = percept.eef_pos
    near = np.linalg.norm(p[:2] - grasp.point[:2]) < 0.03 and abs(p[2] - grasp.point[2]) < 0.03
    if percept.width_change > STILL_WIDTH:  # opening (not the jitter of a twisted grip): finish it
        return Decision(Phase.REOPEN, plan.subgoal, p.copy(), None, -1.0, speed=0.0)
    if percept.width_change < -STILL_WIDTH / 3 and near:
        return Decision(Phase.CLOSE, plan.subgoal, p.copy(), None, 1.0, speed=0.0)
    if not near or percept.width < 0.003:  # closed on nothing, or the handle slipped away
        return Decision(Phase.REOPEN, plan.subgoal, p.copy(), None, -1.0, speed=0.0)
    return None


def _pull(percept: Percept, scene, sub: JointGoal, plan: Plan, joint: JointState) -> Decision:
    """Grasp the handle with the fingers closing along the pull, then pull it open.

    The hand leans PULL_TILT into the fixture, nearly level, so the fingers close above and
    below a handle bar (from above, the rear finger would have to fit between bar and front,
    and the drawer above's handle is in the way); it comes in from the front with the fingers
    pre-shaped to the handle plus PRESHAPE_MARGIN.
    """
    p = percept.eef_pos
    handle = joint.handle_center + plan.noise.grasp_offset
    pull = _turned(joint.motion(joint.handle_center, +1), plan.noise.grasp_yaw)
    thickness = float(np.abs(joint.handle[3:] - joint.handle[:3]) @ np.abs(pull))
    grasp = Grasp(point=handle, closing_xy=pull[:2], width=thickness)  # closing turns vertical with the tilt
    tilt = np.cross([0.0, 0.0, -1.0], -pull) * PULL_TILT
    preshape = thickness + PRESHAPE_MARGIN
    near = np.linalg.norm(p[:2] - handle[:2]) < 0.02 and abs(p[2] - handle[2]) < 0.02
    holding = near and 0.003 < percept.width < thickness + 0.006 and abs(percept.width_change) < STILL_WIDTH
    if holding:
        target = p + pull * LEAD
        target[2] = handle[2]
        return Decision(Phase.PULL, plan.subgoal, target, grasp.yaw, 1.0, speed=0.5, tilt=tilt)
    opening = percept.width_change > STILL_WIDTH / 3
    empty = percept.width < 0.003 and abs(percept.width_change) < STILL_WIDTH
    if near and percept.width < preshape and (opening or empty):
        # Closed on nothing (the handle is not where it was believed): open again; falling
        # back to REOPEN re-plans with a fresh noise draw.
        return Decision(Phase.REOPEN, plan.subgoal, p.copy(), None, -1.0, speed=0.0)
    if near and (percept.width < preshape + 0.004 or percept.width_change < -STILL_WIDTH / 3):
        return Decision(Phase.CLOSE, plan.subgoal, handle.copy(), grasp.yaw, 1.0, speed=0.3, tilt=tilt)
    # Pre-shape: close or open towards the handle's thickness, hold when there.
    error = percept.width - preshape
    gripper = 1.0 if error > 0.004 else (-1.0 if error < -0.004 else 0.0)
    shaped = abs(error) < 0.008
    # Fingers nearly level, above and below the handle: come in from the front.
    front = handle + pull * APPROACH_OFFSET
    safe_z = max(obstacle_top(scene, p[:2], front[:2], exclude=set()) + CLEARANCE, handle[2] + 0.08)
    along = float((p - handle) @ pull)
    lateral = p - handle - along * pull
    lateral[2] = 0.0
    level = float(np.linalg.norm(lateral)) < 0.012 and abs(p[2] - handle[2]) < 0.015
    if level and -0.005 < along < APPROACH_OFFSET + 0.02:  # in front of the handle: move in
        speed = 0.3 if shaped else 0.0
        return Decision(Phase.DESCEND, plan.subgoal, handle.copy(), grasp.yaw, gripper, speed=speed, tilt=tilt)
    xy_error = float(np.linalg.norm(p[:2] - front[:2]))
    if xy_error < 0.01 or (p[2] < safe_z - 0.02 and xy_error < 0.02):
        return Decision(Phase.DESCEND, plan.subgoal, front.copy(), grasp.yaw, gripper, speed=0.6, tilt=tilt)
    if p[2] < safe_z - 0.02:  # low and off to the side: back off from the fixture and rise
        target = np.array([*(p[:2] + pull[:2] * 0.02), safe_z])
        return Decision(Phase.APPROACH, plan.subgoal, target, grasp.yaw, gripper, speed=0.6, tilt=tilt)
    return Decision(Phase.APPROACH, plan.subgoal, np.array([*front[:2], safe_z]), grasp.yaw, gripper, tilt=tilt)


def _push(percept: Percept, scene, sub: JointGoal, plan: Plan, joint: JointState) -> Decision:
    """Closed fingers behind the handle's back face, then push along the closing motion."""
    p = percept.eef_pos
    if joint.hinge:  # a door: push its face partway out from the hinge (the handle edge is out of reach)
        center = joint.anchor + (joint.handle_center - joint.anchor) * HINGE_PUSH_AT
        center[2] = joint.handle_center[2]
        half = 0.0
    else:  # a drawer: push the handle's front face
        center = joint.handle_center.copy()
        half = 0.5 * float(np.abs(joint.handle[3:] - joint.handle[:3]) @ np.abs(joint.axis))
    push = _turned(joint.motion(center, -1), plan.noise.grasp_yaw)
    center = center + plan.noise.grasp_offset
    contact = center - push * half
    contact[2] = center[2]
    ready = contact - push * (FINGER_HALF + PUSH_STANDOFF)
    closing_xy = np.array([-push[1], push[0]])  # the hand's narrow side leads
    yaw = Grasp(point=ready, closing_xy=closing_xy, width=0.0).yaw
    gripper = 1.0  # closed fingers make a stiffer pusher; they close on the way
    tilt = np.cross([0.0, 0.0, -1.0], push) * PUSH_TILT  # turns "down" towards the push
    along = float((p - contact) @ push)
    lateral = p - contact - along * push
    lateral[2] = 0.0
    engaged = -0.08 < along < 0.03 and np.linalg.norm(lateral) < 0.025 and abs(p[2] - contact[2]) < 0.025
    if engaged and percept.width < OPEN_WIDTH:
        target = contact + push * LEAD
        return Decision(Phase.PUSH, plan.subgoal, target, yaw, gripper, speed=0.5, tilt=tilt)
    safe_z = max(obstacle_top(scene, p[:2], ready[:2], exclude=set()) + CLEARANCE, ready[2] + 0.08)
    xy_error = float(np.linalg.norm(p[:2] - ready[:2]))
    if xy_error < 0.008 or (p[2] < safe_z - 0.02 and xy_error < 0.015):
        return Decision(Phase.DESCEND, plan.subgoal, ready, yaw, gripper, speed=0.6, tilt=tilt)
    if p[2] < safe_z - 0.02:  # low and off to the side: rise first
        xy = ready[:2] if xy_error < 0.03 else p[:2]
        return Decision(Phase.APPROACH, plan.subgoal, np.array([*xy, safe_z]), yaw, gripper, speed=0.6, tilt=tilt)
    return Decision(Phase.APPROACH, plan.subgoal, np.array([*ready[:2], safe_z]), yaw, gripper, tilt=tilt)


def _turn(percept: Percept, scene, sub: JointGoal, plan: Plan, joint: JointState) -> Decision:
    """Grasp the knob across its lever next to the axis, then turn the wrist about the axis."""
    lever = joint.handle_center[:2] - joint.anchor[:2]
    lever = lever / max(float(np.linalg.norm(lever)), 1e-9)
    closing = _turned(np.array([-lever[1], lever[0], 0.0]), plan.noise.grasp_yaw)
    # Off the axis along the lever, on the side away from the robot: LIBERO's stoves stand
    # close to the base, where reaching down to the axis itself runs the elbow into its limit.
    # The point turns with the lever, so holding it while turning follows the arc.
    side = 1.0
    base = scene.robot_base
    if base is not None and np.linalg.norm(joint.anchor[:2] - lever * 0.01 - base[:2]) > np.linalg.norm(
        joint.anchor[:2] + lever * 0.01 - base[:2]
    ):
        side = -1.0
    xy = joint.anchor[:2] + side * lever * KNOB_OFFSET
    point = np.array([*xy, joint.part[5] - KNOB_DEPTH]) + plan.noise.grasp_offset
    grasp = Grasp(point=point, closing_xy=closing[:2], width=0.025)
    if percept.width >= OPEN_WIDTH:
        return _reach(percept, scene, plan, grasp, exclude=set())
    held = _holding(percept, plan, grasp)
    if held is not None:
        return held
    on = sub.relation == "turnon"
    goal_position = (joint.open_at if on else joint.closed_at) + (1 if on else -1) * joint.open_sign * (
        margin(joint, sub.relation, "knob") + 0.1
    )
    turn = float(np.clip(goal_position - joint.position, -TURN_STEP, TURN_STEP)) * float(np.sign(joint.axis[2]) or 1.0)
    return Decision(Phase.TURN, plan.subgoal, point, percept.yaw + turn, 1.0, speed=0.3)

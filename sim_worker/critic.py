"""The critic's privileged input: one fixed-size vector that every LIBERO task fills.

One critic serves every task a policy is trained on (`agentic-exec train --tasks 0-9`), so its
input cannot list the task's objects as the raw privileged state does (167 numbers for
libero_spatial 0, 96 for libero_10 3). It holds task-agnostic facts instead: the episode's
grasp facts (`sim_worker.oracle.FactTracker`), how far the task's subgoals are done, where the
object the current subgoal works on is relative to the hand and to its goal, the nearest
obstacle, the contact flag and the elapsed budget. `CRITIC_FIELDS` is the layout (documented
field by field in docs/training.md); `critic_vector` computes it from one step's privileged
state, so a constructed scene gives a known answer.

The current subgoal is the first one in the goal's order (`agentic_exec.task_goals`) that does
not hold, an `Open` precondition skipped once the placement it enables holds; when every
subgoal holds, the last one. Its target point is the moved object's box centre (pick and place)
or the handle of the joint to move (an articulated subgoal); its goal point is the centre of
the target body's top face or the target region's centre (articulated subgoals have none: the
joint's distance to LIBERO's threshold stands in for the distance to the goal).
"""

from __future__ import annotations

import logging

import numpy as np

from agentic_exec.contract import OracleFacts
from agentic_exec.scene import Scene, SceneError, subgoal_satisfied
from agentic_exec.task_goals import GoalError, JointGoal, PlaceGoal, TaskGoal, load_goal

log = logging.getLogger(__name__)

#: (name, size) in vector order; docs/training.md explains each.
CRITIC_FIELDS: tuple[tuple[str, int], ...] = (
    ("contact", 1),
    ("elapsed", 1),
    ("holding", 1),
    ("closed_empty", 1),
    ("misses", 1),
    ("drops", 1),
    ("misplaced", 1),
    ("fallen", 1),
    ("contact_steps", 1),
    ("still_steps", 1),
    ("obstacle_steps", 1),
    ("disturbed_steps", 1),
    ("disturbed", 1),
    ("progress", 1),
    ("remaining", 1),
    ("articulated", 1),
    ("target_from_hand", 3),
    ("target_distance", 1),
    ("goal_from_target", 3),
    ("goal_distance", 1),
    ("target_lift", 1),
    ("target_tilt", 1),
    ("obstacle_distance", 1),
    ("obstacle_from_hand", 3),
)
#: Size of the critic's privileged input for every task (`sim_worker.env.critic_dim`).
CRITIC_DIM = sum(size for _, size in CRITIC_FIELDS)
#: Obstacles farther than this (m) from the hand read as this far, and point nowhere.
FAR_M = 1.0
#: Streaks and counts are clipped here (steps); the normaliser needs no outliers of 200.
MAX_STEPS = 50


def offsets() -> dict[str, slice]:
    """Field name -> its slice of the vector."""
    out, start = {}, 0
    for name, size in CRITIC_FIELDS:
        out[name] = slice(start, start + size)
        start += size
    return out


def task_goal(task_id: str) -> TaskGoal | None:
    """The task's goal, or None when it cannot be parsed (the goal fields then stay 0)."""
    try:
        return load_goal(task_id)
    except GoalError as exc:
        log.info("critic vector of %s without goal fields: %s", task_id, exc)
        return None


def start_poses(privileged) -> dict[str, np.ndarray]:
    """Every body's height and z axis at the start of an episode, [z, axis x, y, z] (for
    `target_lift` and `target_tilt`)."""
    scene = Scene(privileged)
    return {name: np.array([scene.body(name).pos[2], *scene.body(name).rot[:, 2]]) for name in scene.body_names}


def critic_vector(
    privileged,
    goal: TaskGoal | None,
    facts: OracleFacts,
    hand: np.ndarray,
    contact: bool,
    elapsed: float,
    start: dict[str, np.ndarray] | None = None,
) -> np.ndarray:
    """The vector of `CRITIC_FIELDS` for one step: `privileged` the step's privileged state
    (`sim_worker.privileged.privileged_state` or a dict of the same keys), `facts` the tracker's,
    `hand` the grip site, `elapsed` the used fraction of the step budget, `start` the bodies'
    `start_poses` (None: as they stand now). float32, CRITIC_DIM entries."""
    out = np.zeros(CRITIC_DIM, dtype=np.float32)
    at = offsets()
    hand = np.asarray(hand, dtype=float)
    scalars = {
        "contact": float(contact),
        "elapsed": float(elapsed),
        "holding": float(facts.holding),
        "closed_empty": float(facts.closed_empty),
        "misses": facts.misses,
        "drops": facts.drops,
        "misplaced": facts.misplaced,
        "fallen": float(facts.fallen),
        "contact_steps": min(facts.contact_steps, MAX_STEPS),
        "still_steps": min(facts.still_steps, MAX_STEPS),
        "obstacle_steps": min(facts.obstacle_steps, MAX_STEPS),
        "disturbed_steps": min(facts.disturbed_steps, MAX_STEPS),
        "disturbed": float(facts.disturbed),
    }
    for name, value in scalars.items():
        out[at[name]] = value
    out[at["obstacle_distance"]] = FAR_M
    if goal is None or not goal.subgoals:
        return out
    scene = Scene(privileged)
    try:
        n = len(goal.subgoals)
        current = _current(goal, [_holds(scene, goal, sub) for sub in goal.subgoals])
        sub = goal.subgoals[min(current, n - 1)]
        out[at["progress"]] = current / n
        out[at["remaining"]] = n - current
        if isinstance(sub, PlaceGoal):
            _place_fields(out, at, scene, sub, hand, start or {})
        else:
            _joint_fields(out, at, scene, goal, sub, hand)
        _obstacle_fields(out, at, scene, goal, hand)
    except SceneError as exc:  # a privileged state without the goal's entries: goal fields stay 0
        log.debug("critic vector without goal fields: %s", exc)
    return out


def _holds(scene: Scene, goal: TaskGoal, sub) -> bool:
    if isinstance(sub, PlaceGoal):
        return subgoal_satisfied(scene, sub)
    from services.backends.scripted.joints import JointStateError, joint_states, relation_holds

    try:
        joints = joint_states(scene.raw, sub.target, sub.fixture, goal.categories[sub.fixture])
        return relation_holds(sub.relation, joints)
    except JointStateError as exc:
        raise SceneError(str(exc)) from None


def _current(goal: TaskGoal, done: list[bool]) -> int:
    """The first subgoal that does not hold (a precondition only while what it enables does not);
    len(subgoals) when all hold. A later subgoal that holds before its turn (a Close of a drawer
    that starts closed) is not progress."""
    for k, sub in enumerate(goal.subgoals):
        enables = getattr(sub, "precondition_of", None)
        if done[k] or (enables is not None and done[enables]):
            continue
        return k
    return len(goal.subgoals)


def _place_fields(out, at, scene: Scene, sub: PlaceGoal, hand, start: dict[str, np.ndarray]) -> None:
    obj = scene.body(sub.obj)
    target = obj.center
    if sub.target_is_site:
        goal = scene.site(sub.target).pos
    else:
        body = scene.body(sub.target)
        goal = np.array([*body.center[:2], body.top])
    out[at["target_from_hand"]] = target - hand
    out[at["target_distance"]] = np.linalg.norm(target - hand)
    out[at["goal_from_target"]] = goal - target
    out[at["goal_distance"]] = np.linalg.norm(goal - target)
    began = start.get(sub.obj, np.array([obj.pos[2], *obj.rot[:, 2]]))
    out[at["target_lift"]] = obj.pos[2] - began[0]
    # Against its own start, not the world's z: some objects rest on their side from the start.
    out[at["target_tilt"]] = 1.0 - float(obj.rot[:, 2] @ began[1:])


def _joint_fields(out, at, scene: Scene, goal: TaskGoal, sub: JointGoal, hand) -> None:
    from services.backends.scripted.joints import acting_joint, joint_states

    joint = acting_joint(sub.relation, joint_states(scene.raw, sub.target, sub.fixture, goal.categories[sub.fixture]))
    out[at["articulated"]] = 1.0
    handle = joint.handle_center
    out[at["target_from_hand"]] = handle - hand
    out[at["target_distance"]] = np.linalg.norm(handle - hand)
    # How far the joint still has to move to pass LIBERO's threshold (m or rad; 0 once it holds).
    if sub.relation in ("open", "turnon"):
        left = joint.open_sign * (joint.open_at - joint.position)
    else:
        left = joint.open_sign * (joint.position - joint.closed_at)
    out[at["goal_distance"]] = max(0.0, left)


def _obstacle_fields(out, at, scene: Scene, goal: TaskGoal, hand) -> None:
    """The nearest object or fixture that no subgoal names (tables are none), as a box."""
    named = {sub.obj for sub in goal.subgoals} | {sub.target for sub in goal.subgoals}
    best, nearest = FAR_M, None
    for name in scene.body_names:
        if "table" in goal.categories.get(name, name) or any(n == name or n.startswith(name + "_") for n in named):
            continue
        body = scene.body(name)
        point = np.clip(hand, body.lo, body.hi)
        distance = float(np.linalg.norm(point - hand))
        if distance < best:
            best, nearest = distance, point
    out[at["obstacle_distance"]] = best
    if nearest is not None:
        out[at["obstacle_from_hand"]] = nearest - hand

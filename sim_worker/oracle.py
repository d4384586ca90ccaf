"""Privileged facts about an episode, read from the simulator: what the oracle supervisor decides
on (docs/oracle.md) and how a failed episode ended (`EpisodeRecord.failure`).

`FactTracker` follows one LIBERO env step by step. It reads MuJoCo's contact list for whether the
fingers hold a goal object (robosuite's grasp test over each finger's geoms, not only its pad: a
bowl held by the rim often touches one finger's body, not its pad), the goal
objects' heights for a fall, whether the robot touches an obstacle (an object or fixture no
subgoal names: `obstacle_steps`), and the grip site and finger width from the proprioceptive state
for misses, drops and stalls. Goal objects are the objects of the task's pick-and-place
subgoals (`agentic_exec.task_goals`, the parser the scripted expert reads its goals with, and
`agentic_exec.scene` for whether a placement holds); a task without any (only articulated
subgoals) gets facts without grasps.

Nothing here changes the simulation; a step costs about 15 µs (geom-id masks over the contact list), plus the
privileged-state read (~0.3 ms) when `facts()` is asked for the progress.
"""

from __future__ import annotations

import logging

import mujoco
import numpy as np

from agentic_exec.contract import EndReason, OracleFacts

log = logging.getLogger(__name__)

#: Finger width (m) below which the gripper counts as closed (fully open is about 0.078).
CLOSED_WIDTH = 0.07
#: Width change per step (m) below which the fingers count as still; above it, as opening.
STILL_WIDTH = 0.0015
#: Grip-site motion per step (m) below which the arm counts as still.
STILL_M = 0.001
#: Drop (m) below the lowest resting object of the scene after which a goal object counts as
#: fallen off the table. Not below its own start: a bowl taken from a cabinet top (libero_spatial
#: 9) or a drawer (4) ends on the plate 0.16-0.23 m lower, and that is the task done.
FALL_M = 0.15
#: Finger opening (m) beyond the width while holding that makes a loss a release, not a drop.
OPENED_WIDTH = 0.005
#: Height (m) above its starting height at which a goal object touched by one finger counts as held.
LIFTED_M = 0.01
#: Steps a grasp or its loss must last to count (the pads' contacts flicker for a step or two).
DEBOUNCE = 3
#: A budget failure whose last this many steps stood still is "stalled" (2 s at 20 Hz).
STALL_STEPS = 40

#: How a failed episode ended (EpisodeRecord.failure), in the order `classify` tests them.
FAILURES = ("reset", "fell", "dropped", "missed_grasp", "misplaced", "stalled", "budget")


class FactTracker:
    """Oracle facts of one env's current episode. `reset(raw)` after every env reset, `update(...)`
    after every step; `facts()` and `classify(reason)` at any time."""

    def __init__(self, task_id: str):
        self.task_id = task_id
        self._goals = _place_goals(task_id)
        self._named = _goal_names(task_id)
        self._sim = None
        self.reset(None)

    def reset(self, raw) -> None:
        """Start a new episode on the raw LIBERO env `raw` (None: no env, no grasp facts)."""
        self._raw = raw
        if raw is not None and raw.sim is not self._sim:
            self._index(raw)
        self._start_z = self._heights() if raw is not None else np.zeros(0)
        #: The height of the lowest movable object at the start: the table (or floor) they rest on.
        self._rest_z = self._lowest_rest() if raw is not None else 0.0
        self._prev_pos: np.ndarray | None = None
        self._prev_width: float | None = None
        self.misses = self.drops = self.misplaced = 0
        self.contact_steps = self.still_steps = self.obstacle_steps = 0
        self.disturbed_steps, self._disturbed = 0, False
        self._held_streak = self._lost_streak = self._empty_streak = 0
        self._holding = False
        self._closure_held = False  # the current closure of the fingers held an object
        self._closure_counted = False  # ... or already counted as a miss
        self._held_width = 0.0
        #: "dropped" or "missed_grasp": the last grasp event, cleared by a new grasp.
        self.last_loss = ""

    def note_disturbance(self, disturbed: bool) -> None:
        """Whether the action of the step just taken was replaced by a disturbance (the episode
        loop knows; the simulator does not)."""
        self._disturbed = bool(disturbed)
        self.disturbed_steps += int(disturbed)

    def update(self, eef_pos: np.ndarray, width: float, contact: bool) -> None:
        """Account for one control step: grip-site position and finger width after it, the contact flag."""
        eef_pos = np.asarray(eef_pos, dtype=float)
        change = 0.0 if self._prev_width is None else width - self._prev_width
        moved = np.inf if self._prev_pos is None else float(np.linalg.norm(eef_pos - self._prev_pos))
        self._prev_pos, self._prev_width = eef_pos, width
        self.still_steps = self.still_steps + 1 if moved < STILL_M else 0
        self.contact_steps = self.contact_steps + 1 if contact else 0
        self.obstacle_steps = self.obstacle_steps + 1 if self._touches_obstacle() else 0
        closed = width < CLOSED_WIDTH
        if not closed:
            self._closure_held = self._closure_counted = False

        grasped, touching = self._grasp()
        if grasped:
            self._held_streak, self._lost_streak = self._held_streak + 1, 0
            self._held_width = width
            if self._held_streak >= DEBOUNCE - 1:
                self._holding, self._closure_held, self.last_loss = True, True, ""
        else:
            self._held_streak = 0
            if self._holding:
                self._lost_streak += 1
                if self._lost_streak >= DEBOUNCE:
                    self._holding = False
                    if not self._placed():
                        # Fingers that opened let go (the policy, or a rollback); still closed, it slipped out.
                        opened = width > self._held_width + OPENED_WIDTH
                        self.drops += not opened
                        self.misplaced += opened
                        self.last_loss = "misplaced" if opened else "dropped"

        empty = closed and not touching and not self._holding and abs(change) < STILL_WIDTH
        self._empty_streak = self._empty_streak + 1 if empty else 0
        if self._empty_streak >= DEBOUNCE and not self._closure_held and not self._closure_counted:
            self.misses += 1
            self._closure_counted = True
            self.last_loss = "missed_grasp"

    def facts(self) -> OracleFacts:
        progress = self._progress()
        return OracleFacts(
            holding=self._holding,
            closed_empty=self._empty_streak >= DEBOUNCE,
            misses=self.misses,
            drops=self.drops,
            fallen=self._fallen(),
            contact_steps=self.contact_steps,
            still_steps=self.still_steps,
            progress=progress,
            subgoals=len(self._goals),
            misplaced=self.misplaced,
            obstacle_steps=self.obstacle_steps,
            disturbed_steps=self.disturbed_steps,
            disturbed=self._disturbed,
        )

    def classify(self, reason: str) -> str:
        """How an episode that ended for `reason` (an `EndReason`) failed: "" for a
        success, else one of FAILURES: "reset" (a RESET directive), "fell" (a goal object fell off
        the table), "dropped" / "missed_grasp" / "misplaced" (the last grasp slipped out of the
        closed fingers, closed on nothing, or was let go off the target, and nothing was held at
        the end), "stalled" (the arm stood still for the last STALL_STEPS
        steps), "budget" (the budget ran out while the policy was still at work)."""
        if reason == EndReason.SUCCESS:
            return ""
        if reason == EndReason.RESET:
            return "reset"
        if self._fallen():
            return "fell"
        if not self._holding and self.last_loss:
            return self.last_loss
        if self.still_steps >= STALL_STEPS:
            return "stalled"
        return "budget"

    # --- the simulator -------------------------------------------------------------------------

    def _index(self, raw) -> None:
        model = raw.sim.model._model
        self._sim = raw.sim

        def ids(names) -> np.ndarray:
            """A mask over geom ids: True for the named geoms."""
            mask = np.zeros(model.ngeom, dtype=bool)
            found = [mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, n) for n in names]
            mask[[i for i in found if i >= 0]] = True
            return mask

        gripper = raw.robots[0].gripper
        self._fingers = [ids(gripper.important_geoms[g]) for g in ("left_finger", "right_finger")]
        self._objects, self._bodies = [], []
        for goal in self._goals:
            try:
                obj = raw.get_object(goal.obj)
            except (KeyError, AttributeError):
                continue
            self._objects.append(ids(obj.contact_geoms))
            self._bodies.append(raw.obj_body_id[goal.obj])
        # Obstacles: every object and fixture of the scene that no subgoal names (neither moved
        # nor a target), with its child bodies; the table, the floor and the robot are none.
        robot_root = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, raw.robots[0].robot_model.root_body)
        self._robot = _under(model, [robot_root])
        scene = {**getattr(raw, "objects_dict", {}), **getattr(raw, "fixtures_dict", {})}
        roots = [
            mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, obj.root_body)
            for name, obj in scene.items()
            if not any(n == name or n.startswith(name + "_") for n in self._named)
        ]
        self._obstacles = _under(model, [r for r in roots if r >= 0])
        movable = getattr(raw, "objects_dict", {})
        self._movable = [raw.obj_body_id[n] for n in movable if n in getattr(raw, "obj_body_id", {})]

    def _heights(self) -> np.ndarray:
        return np.array([self._raw.sim.data._data.xpos[b][2] for b in self._bodies], dtype=float)

    def _lowest_rest(self) -> float:
        xpos = self._raw.sim.data._data.xpos
        heights = [xpos[b][2] for b in self._movable] or [xpos[b][2] for b in self._bodies]
        return float(min(heights, default=0.0))

    def _grasp(self) -> tuple[bool, bool]:
        """(a goal object is held, a finger touches one). Held: both fingers touch it, or one
        does and it is lifted off where it stood (a bowl hooked by its rim on one finger)."""
        if self._raw is None or not self._objects:
            return False, False
        data = self._raw.sim.data._data
        if data.ncon == 0:
            return False, False
        g1, g2 = data.contact.geom1[: data.ncon], data.contact.geom2[: data.ncon]
        held = touched = False
        for k, mask in enumerate(self._objects):
            first, second = mask[g1], mask[g2]
            if not (first.any() or second.any()):
                continue
            other = np.concatenate([g2[first], g1[second]])  # what the object touches
            fingers = sum(bool(finger[other].any()) for finger in self._fingers)
            touched |= fingers > 0
            if fingers == 2 or (fingers == 1 and self._heights()[k] > self._start_z[k] + LIFTED_M):
                held = True
        return held, touched

    def _touches_obstacle(self) -> bool:
        """A robot geom touches an obstacle geom (see `_index`)."""
        if self._raw is None:
            return False
        data = self._raw.sim.data._data
        if data.ncon == 0 or not self._obstacles.any():
            return False
        g1, g2 = data.contact.geom1[: data.ncon], data.contact.geom2[: data.ncon]
        return bool(np.any((self._robot[g1] & self._obstacles[g2]) | (self._robot[g2] & self._obstacles[g1])))

    def _fallen(self) -> bool:
        if self._raw is None or not self._bodies:
            return False
        return bool(np.any(self._heights() < self._rest_z - FALL_M))

    def _placed(self) -> bool:
        """Whether every goal object whose subgoal it is stands where it must (then a loss is a release)."""
        return self._progress() == len(self._goals) and bool(self._goals)

    def _progress(self) -> int:
        if self._raw is None or not self._goals:
            return 0
        from agentic_exec.scene import Scene, SceneError, subgoal_satisfied
        from sim_worker.privileged import privileged_state

        scene = Scene(privileged_state(self._raw))
        try:
            return sum(subgoal_satisfied(scene, goal) for goal in self._goals)
        except SceneError:
            return 0


def _under(model, roots: list[int]) -> np.ndarray:
    """A mask over geom ids: True for the geoms of the bodies `roots` and their descendants."""
    inside = np.zeros(model.nbody, dtype=bool)
    inside[roots] = True
    for b in range(1, model.nbody):  # a parent's id is below its child's
        inside[b] |= inside[model.body_parentid[b]]
    return inside[model.geom_bodyid]


def _goal_names(task_id: str) -> set[str]:
    """What the task's subgoals name: the objects they move and their targets (objects,
    fixtures or regions of them); empty when the goal cannot be parsed."""
    from agentic_exec.task_goals import GoalError, PlaceGoal, load_goal

    try:
        goal = load_goal(task_id)
    except GoalError:
        return set()
    names = set()
    for sub in goal.subgoals:
        names |= {sub.obj, sub.target} if isinstance(sub, PlaceGoal) else {sub.target, getattr(sub, "fixture", "")}
    return names - {""}


def _place_goals(task_id: str) -> list:
    """The task's pick-and-place subgoals; [] when it has none or cannot be parsed."""
    from agentic_exec.task_goals import GoalError, PlaceGoal, load_goal

    try:
        goal = load_goal(task_id)
    except GoalError as exc:
        log.info("no goal objects for oracle facts of %s: %s", task_id, exc)
        return []
    return [sub for sub in goal.subgoals if isinstance(sub, PlaceGoal)]

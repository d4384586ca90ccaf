"""LIBERO task goals: task id -> BDDL file -> ordered subgoals, and the articulated fixtures
LIBERO's predicates test (`ARTICULATED`, `KNOBS`).

Goals come from the BDDL file that the LIBERO benchmark names for a task id "<suite>/<task
index>" (e.g. "libero_spatial/3"), so a process without a simulator (the scripted expert's action
server) reads them as the simulation worker does (its failure facts, `sim_worker/oracle.py`).
Parsed goals are cached per task id. Supported predicates: `On`, `In` (pick and place) and `Open`,
`Close`, `Turnon`, `Turnoff` of LIBERO's articulated fixtures (drawers, the microwave door,
stove knobs; `ARTICULATED`); anything else makes `load_goal` raise GoalError.

Order and preconditions come from the goal itself: `In(x, <region of an articulated
fixture>)` needs that region open, so an `Open` precondition subgoal goes before it (pending
only while the `In` is); a `Close` of a fixture goes after every placement into it.
"""

from __future__ import annotations

import functools
import threading
from dataclasses import dataclass

#: Per fixture category: which way a joint is "open"/"on" (+1: larger positions, -1: smaller),
#: the open (or on) threshold and the closed (or off) threshold, as LIBERO compares them.
#: A closed drawer of the wooden cabinet must be pushed past 0 (its slide stops at 0.01).
ARTICULATED: dict[str, tuple[int, float, float]] = {
    "wooden_cabinet": (-1, -0.14, 0.0),
    "white_cabinet": (-1, -0.14, 0.0),
    "yellow_cabinet": (-1, -0.14, 0.0),
    "short_cabinet": (+1, 0.10, 0.0),
    "short_fridge": (+1, 2.0, 0.0),
    "microwave": (-1, -1.3, -0.005),
    "flat_stove": (+1, 0.5, 0.0),
    "yellow_stove": (+1, 0.5, 0.0),
}
#: Categories whose joint is a knob that `Turnon`/`Turnoff` turn (the others open and close).
KNOBS = frozenset({"flat_stove", "yellow_stove"})

#: What the scripted expert can do, quoted in every refusal.
SUPPORTED = (
    "goals made of On(<object>, <object or region>), In(<object>, <region>) and Open/Close/Turnon/Turnoff"
    "(<articulated fixture or its region>) predicates (all 40 tasks of libero_spatial, libero_object, "
    "libero_goal and libero_10)"
)
PLACE_PREDICATES = ("on", "in")
JOINT_PREDICATES = ("open", "close", "turnon", "turnoff")
SUPPORTED_PREDICATES = PLACE_PREDICATES + JOINT_PREDICATES


class GoalError(ValueError):
    """A task id cannot be resolved, or its goal uses predicates outside `SUPPORTED_PREDICATES`."""


@dataclass(frozen=True)
class PlaceGoal:
    """Put `obj` On or In `target`.

    `target` is an object/fixture name (key prefix of `<name>/pos` in the privileged state)
    or a region site name; `target_is_site` says which. `relation` is "on" or "in".
    """

    relation: str
    obj: str
    target: str
    target_is_site: bool


@dataclass(frozen=True)
class JointGoal:
    """Open, Close, Turnon or Turnoff `target` (an articulated fixture or one of its regions).

    `fixture` is the fixture whose joints move; `precondition_of` is the index of the subgoal
    this one only enables (an `Open` before an `In`), None for the task's own goals.
    """

    relation: str
    target: str
    fixture: str
    precondition_of: int | None = None

    @property
    def obj(self) -> str:
        """What the hand works on (the fixture), for code that asks any subgoal for it."""
        return self.fixture


@dataclass(frozen=True)
class TaskGoal:
    """A task's conjunctive goal as ordered subgoals, plus the scene's object categories."""

    task_id: str
    instruction: str
    subgoals: tuple[PlaceGoal | JointGoal, ...]
    #: object name -> BDDL category (e.g. "akita_black_bowl_1" -> "akita_black_bowl").
    categories: dict[str, str]
    #: names declared as fixtures in the BDDL (tables, cabinets, stoves).
    fixtures: frozenset[str]


def fixture_of(target: str, categories: dict[str, str]) -> str | None:
    """The articulated fixture a target names: itself, or the fixture whose region it is."""
    candidates = [name for name in categories if target == name or target.startswith(name + "_")]
    candidates = [name for name in candidates if categories[name] in ARTICULATED]
    return max(candidates, key=len) if candidates else None


def bddl_path(task_id: str) -> tuple[str, str]:
    """(BDDL file path, language instruction) of a LIBERO benchmark task id."""
    from agentic_exec.suites import TaskSelectionError, parse_task_id, task_info

    try:
        info = task_info(*parse_task_id(task_id))
    except TaskSelectionError as exc:
        raise GoalError(str(exc)) from None
    return info.bddl_file, info.instruction


def parse_goal(task_id: str, path: str, instruction: str = "") -> TaskGoal:
    """Parse a BDDL file's goal into a TaskGoal; raises GoalError for unsupported goals."""
    from libero.libero.envs.bddl_utils import robosuite_parse_problem

    problem = robosuite_parse_problem(path)
    categories = {name: category for category, names in problem["objects"].items() for name in names}
    fixture_names = {name for names in problem["fixtures"].values() for name in names}
    categories.update({name: category for category, names in problem["fixtures"].items() for name in names})
    regions = set(problem["regions"])

    places: list[PlaceGoal] = []
    joint_goals: list[JointGoal] = []
    for predicate in problem["goal_state"]:
        name, *args = (str(part).lower() for part in predicate)
        arity = 2 if name in PLACE_PREDICATES else 1
        if name not in SUPPORTED_PREDICATES or len(args) != arity:
            raise GoalError(
                f"task {task_id} needs {name.capitalize()}({', '.join(args)}), which the scripted expert "
                f"cannot do; it supports {SUPPORTED}"
            )
        if name in JOINT_PREDICATES:
            joint_goals.append(_joint_goal(task_id, name, args[0], categories))
            continue
        obj, target = args
        if obj not in categories or obj in fixture_names:
            raise GoalError(f"task {task_id}: {name}({obj}, {target}) moves {obj!r}, which is not a movable object")
        places.append(PlaceGoal(name, obj, target, target_is_site=target in regions and target not in categories))
    return TaskGoal(
        task_id=task_id,
        instruction=instruction or problem.get("language_instruction", ""),
        subgoals=order_subgoals(places, joint_goals, categories),
        categories=categories,
        fixtures=frozenset(fixture_names),
    )


def _joint_goal(task_id: str, relation: str, target: str, categories: dict[str, str]) -> JointGoal:
    fixture = fixture_of(target, categories)
    if fixture is None:
        known = ", ".join(sorted(ARTICULATED))
        raise GoalError(
            f"task {task_id} needs {relation.capitalize()}({target}), but {target!r} is not an articulated "
            f"fixture the scripted expert knows (it knows {known})"
        )
    knob = categories[fixture] in KNOBS
    if knob != (relation in ("turnon", "turnoff")):
        what = "a knob, which turns on and off" if knob else "a door or drawer, which opens and closes"
        raise GoalError(f"task {task_id} needs {relation.capitalize()}({target}), but {fixture!r} is {what}")
    return JointGoal(relation, target, fixture)


def order_subgoals(
    places: list[PlaceGoal], joint_goals: list[JointGoal], categories: dict[str, str]
) -> tuple[PlaceGoal | JointGoal, ...]:
    """Subgoals in the order the expert works on them.

    Opening, turning on/off and the placements keep the BDDL order, an `Open` precondition
    goes right before each `In` into a region of an articulated fixture (unless the goal
    itself opens it), and each `Close` goes after the placements into its fixture.
    """
    closes = [goal for goal in joint_goals if goal.relation == "close"]
    ordered: list[PlaceGoal | JointGoal] = [goal for goal in joint_goals if goal.relation != "close"]
    opened = {goal.target for goal in ordered if goal.relation == "open"}
    for place in places:
        fixture = fixture_of(place.target, categories) if place.relation == "in" else None
        if fixture is not None and categories[fixture] not in KNOBS and place.target not in opened:
            target = place.target if place.target.startswith(fixture + "_") and "_region" in place.target else fixture
            ordered.append(JointGoal("open", target, fixture, precondition_of=len(ordered) + 1))
        ordered.append(place)
    ordered.extend(closes)
    return tuple(ordered)


_lock = threading.Lock()


@functools.lru_cache(maxsize=256)
def _load_goal_cached(task_id: str) -> TaskGoal:
    path, instruction = bddl_path(task_id)
    return parse_goal(task_id, path, instruction)


def load_goal(task_id: str) -> TaskGoal:
    """The goal of a LIBERO task id, parsed once and cached (thread safe)."""
    with _lock:  # robosuite's parser and benchmark lookup are not known to be reentrant
        return _load_goal_cached(task_id)

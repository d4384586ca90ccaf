"""Task goals for the scripted expert: task id -> BDDL file -> pick-and-place subgoals.

The backend process has no simulator, so goals come from the BDDL file that the LIBERO
benchmark names for a task id "<suite>/<task index>" (e.g. "libero_spatial/3"). Parsed
goals are cached per task id. Only `On` and `In` goals are supported; any other predicate
(`Open`, `Close`, `Turnon`, ...) makes `load_goal` raise GoalError naming what is.
"""

from __future__ import annotations

import functools
import threading
from dataclasses import dataclass

#: What the expert can do, quoted in every refusal.
SUPPORTED = (
    "goals made only of On(<object>, <object or region>) and In(<object>, <region>) predicates "
    "(all of libero_spatial and libero_object, part of libero_goal and libero_10)"
)
SUPPORTED_PREDICATES = ("on", "in")


class GoalError(ValueError):
    """A task id cannot be resolved, or its goal uses predicates the expert lacks."""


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
class TaskGoal:
    """A task's conjunctive goal as ordered subgoals, plus the scene's object categories."""

    task_id: str
    instruction: str
    subgoals: tuple[PlaceGoal, ...]
    #: object name -> BDDL category (e.g. "akita_black_bowl_1" -> "akita_black_bowl").
    categories: dict[str, str]
    #: names declared as fixtures in the BDDL (tables, cabinets, stoves).
    fixtures: frozenset[str]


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

    subgoals = []
    for predicate in problem["goal_state"]:
        name, *args = (str(part).lower() for part in predicate)
        if name not in SUPPORTED_PREDICATES or len(args) != 2:
            raise GoalError(
                f"task {task_id} needs {name.capitalize()}({', '.join(args)}), which the scripted expert "
                f"cannot do; it supports {SUPPORTED}"
            )
        obj, target = args
        if obj not in categories or obj in fixture_names:
            raise GoalError(f"task {task_id}: {name}({obj}, {target}) moves {obj!r}, which is not a movable object")
        subgoals.append(PlaceGoal(name, obj, target, target_is_site=target in regions and target not in categories))
    return TaskGoal(
        task_id=task_id,
        instruction=instruction or problem.get("language_instruction", ""),
        subgoals=tuple(subgoals),
        categories=categories,
        fixtures=frozenset(fixture_names),
    )


_lock = threading.Lock()


@functools.lru_cache(maxsize=256)
def _load_goal_cached(task_id: str) -> TaskGoal:
    path, instruction = bddl_path(task_id)
    return parse_goal(task_id, path, instruction)


def load_goal(task_id: str) -> TaskGoal:
    """The goal of a LIBERO task id, parsed once and cached (thread safe)."""
    with _lock:  # robosuite's parser and benchmark lookup are not known to be reentrant
        return _load_goal_cached(task_id)

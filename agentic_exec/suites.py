"""LIBERO suites as the common evaluators run them (docs/method.md#evaluation)."""

from __future__ import annotations

import contextlib
import io
import os
from dataclasses import dataclass
from functools import cache

#: Control-step budget per suite after the settle steps (openpi / OpenVLA LIBERO evaluators).
STEP_BUDGETS: dict[str, int] = {
    "libero_spatial": 220,
    "libero_object": 280,
    "libero_goal": 300,
    "libero_10": 520,
}
SUITES = tuple(STEP_BUDGETS)
SETTLE_STEPS = 10
#: Fixed initial states per task: every LIBERO task has 50, and episode e of a task starts from
#: initial state `init_state_of(e)`.
INIT_STATES = 50


def init_state_of(episode: int) -> int:
    """The initial state episode number `episode` of a task starts from: they repeat every INIT_STATES."""
    return episode % INIT_STATES


class TaskSelectionError(ValueError):
    """A suite, task or initial-state selection does not exist; the message lists what does."""


@dataclass(frozen=True)
class TaskInfo:
    suite: str
    index: int
    name: str
    instruction: str
    bddl_file: str
    n_init_states: int

    @property
    def task_id(self) -> str:
        """Wire identifier "<suite>/<index>" (Observation.task_id)."""
        return f"{self.suite}/{self.index}"


def check_suite(suite: str) -> str:
    if suite not in STEP_BUDGETS:
        raise TaskSelectionError(f"unknown suite {suite!r}; choose one of {', '.join(SUITES)}")
    return suite


@cache
def _benchmark(suite: str):
    from libero.libero import benchmark

    with contextlib.redirect_stdout(io.StringIO()):  # it prints the task order it applies
        return benchmark.get_benchmark_dict()[check_suite(suite)]()


def task_info(suite: str, index: int) -> TaskInfo:
    """Look up one task of a suite; raises TaskSelectionError for a bad index."""
    from libero.libero import get_libero_path

    bench = _benchmark(suite)
    if not 0 <= index < bench.n_tasks:
        raise TaskSelectionError(f"{suite} has tasks 0-{bench.n_tasks - 1}; got {index}")
    task = bench.get_task(index)
    bddl = os.path.join(get_libero_path("bddl_files"), task.problem_folder, task.bddl_file)
    return TaskInfo(suite, index, task.name, task.language, bddl, len(init_states(suite, index)))


@cache
def init_states(suite: str, index: int):
    """The benchmark's fixed initial MuJoCo states for a task, shape [n, state_dim]."""
    return _benchmark(suite).get_task_init_states(index)


def parse_task_id(task_id: str) -> tuple[str, int]:
    """Split "<suite>/<index>"; raises TaskSelectionError on anything else."""
    suite, sep, index = task_id.partition("/")
    if not sep or not index.isdigit():
        raise TaskSelectionError(f"task id {task_id!r} is not '<suite>/<index>' (e.g. 'libero_spatial/0')")
    return check_suite(suite), int(index)


def parse_task_range(text: str, n_tasks: int = 10) -> list[int]:
    """Parse "0-9", "0,2,5", "3" or "all" into sorted task indices within [0, n_tasks)."""
    if text.strip() == "all":
        return list(range(n_tasks))
    out: set[int] = set()
    for part in text.split(","):
        part = part.strip()
        lo, sep, hi = part.partition("-")
        if not lo.isdigit() or (sep and not hi.isdigit()):
            raise TaskSelectionError(f"bad task selection {text!r}: use e.g. '0-9', '0,3,7' or 'all'")
        first, last = int(lo), int(hi) if sep else int(lo)
        if first > last or last >= n_tasks:
            raise TaskSelectionError(f"bad task selection {text!r}: tasks are 0-{n_tasks - 1}")
        out.update(range(first, last + 1))
    return sorted(out)


def format_task_range(indices: list[int]) -> str:
    """The shortest text `parse_task_range` reads back as `indices`: [0, 1, 2, 5] -> "0-2,5"."""
    runs: list[list[int]] = []
    for index in sorted(set(indices)):
        if runs and index == runs[-1][1] + 1:
            runs[-1][1] = index
        else:
            runs.append([index, index])
    return ",".join(str(a) if a == b else f"{a}-{b}" for a, b in runs)

"""`agentic-exec record-demos`: episodes of the scripted expert (noise 0 unless told otherwise)
through the ordinary rollout, the successful ones written as one demonstration file per task in
LIBERO's HDF5 layout (`agentic_exec.demos`, docs/diffusion_policy.md#demonstration-files).

The rollout does the work (action server, workers, run directory, progress bar); with
`record=True` every episode file also holds each step's `demo_observation` and simulator
state, and this module only gathers the successful ones. Rerun with the same `--run-dir`, the
rollout resumes: finished episodes are not run again.
"""

from __future__ import annotations

import argparse
import json
import logging
from pathlib import Path

import numpy as np
from pydantic import Field

from agentic_exec.config import Config
from agentic_exec.suites import SETTLE_STEPS
from sim_worker.rollout import RolloutConfig, RolloutError, run_rollout
from sim_worker.run_dir import RunDir

log = logging.getLogger(__name__)

#: Image size of `--images` when given without a value.
DEFAULT_IMAGE_SIZE = 128


class RecordConfig(Config):
    """A demonstration recording. `rollout` sets suite, tasks, episodes, backend and run dir."""

    rollout: RolloutConfig
    """The episodes (record=True is set here)."""
    out_dir: Path = Path("demos")
    """Directory of the demonstration files, one per task: <suite>_t<TT>_demo.hdf5."""
    image_size: int | None = Field(default=None, gt=0)
    """Also store agentview and wrist images of this size (square, uint8); None: low-dimensional only."""

    def demo_path(self, task: int) -> Path:
        return self.out_dir / f"{self.rollout.suite}_t{task:02d}_demo.hdf5"


def file_attrs(suite: str, task: int, meta: dict, settings: dict) -> dict:
    """The `data` attributes of a task's file: LIBERO's env_args / problem_info / bddl_file_name
    and ours under `agentic_exec`."""
    from libero.libero.envs.bddl_utils import get_problem_info

    from agentic_exec.suites import task_info

    info = task_info(suite, task)
    problem = get_problem_info(info.bddl_file)
    env_kwargs = {
        "bddl_file_name": info.bddl_file,
        "robots": ["Panda"],
        "controller": "OSC_POSE",
        "control_freq": 20,
        "hard_reset": False,
    }
    return {
        "env_name": problem["problem_name"],
        "problem_info": problem,
        "bddl_file_name": info.bddl_file,
        "env_args": {
            "type": 1,
            "env_name": problem["problem_name"],
            "problem_name": problem["problem_name"],
            "bddl_file": info.bddl_file,
            "env_kwargs": env_kwargs,
        },
        "agentic_exec": {
            "suite": suite,
            "task_index": task,
            "task_id": info.task_id,
            "instruction": info.instruction,
            "policy": meta,
            "settle_steps": SETTLE_STEPS,
            "quaternions": "xyzw",
            "images": "rotated 180 degrees, as sim_worker.env gives them to policies",
            **settings,
        },
    }


def episode_demo(path: Path, row: dict):
    """A `Demo` from an episode file written with record=True."""
    from agentic_exec.demos import Demo

    with np.load(path) as z:
        obs = {k.removeprefix("obs."): z[k] for k in z.files if k.startswith("obs.")}
        if not obs:
            raise RolloutError(f"{path} holds no recorded observations (was it run with record=True?)")
        states = z["sim_states"] if "sim_states" in z.files else None
        executed = z["actions"]
        # The labels are what the expert commanded; under a push (--disturb) the robot executed
        # noise instead for a few steps, under --jitter noisy commands, and a policy must not
        # learn to imitate the noise.
        commanded = z["policy_actions"] if "policy_actions" in z.files else executed
    attrs = {"episode_id": row["episode_id"], "init_state_index": row["init_state"], "seed": row["seed"]}
    if row.get("disturbed_at") is not None:
        attrs["disturbed_at"] = int(row["disturbed_at"])
    if states is not None and len(states):
        attrs["init_state"] = states[0]
    differs = not np.array_equal(commanded, executed)
    return Demo(actions=commanded, obs=obs, states=states, attrs=attrs, executed_actions=executed if differs else None)


def check_outputs(cfg: RecordConfig) -> None:
    """Refuse, before any episode runs, to write over a demonstration file another recording made
    (another run directory: other episodes, perhaps other options). The same recording, resumed
    with its --run-dir, writes its files again."""
    from agentic_exec.demos import DemoError, file_attributes

    for task in cfg.rollout.tasks:
        path = cfg.demo_path(task)
        if not path.exists():
            continue
        try:
            ours = file_attributes(path).get("agentic_exec")
        except DemoError as e:
            raise RolloutError(
                f"{path} exists and is not a demonstration file ({e}); move it or choose another --out"
            ) from e
        recorded_by = ours.get("run_dir") if isinstance(ours, dict) else None
        if recorded_by != str(cfg.rollout.run_dir):
            source = f"the recording in {recorded_by}" if recorded_by else "another program"
            resume = f"--run-dir {recorded_by} resumes that recording, " if recorded_by else ""
            raise RolloutError(
                f"{path} exists, written by {source}: {resume}choose another --out, "
                "or delete the file to record it anew"
            )


def record_demos(cfg: RecordConfig, progress: bool = True) -> list[dict]:
    """Run the episodes and write one file per task; returns one report row per task."""
    from agentic_exec.demos import save_demos

    check_outputs(cfg)

    cameras = {}
    if cfg.image_size:
        cameras = {c: (cfg.image_size, cfg.image_size) for c in ("agentview", "wrist")}
    rollout = cfg.rollout.replace(record=True, save_episodes=True, record_cameras=cameras)
    summary = run_rollout(rollout, progress=progress)
    run_dir = RunDir(rollout.run_dir)
    rows = run_dir.read_episodes()
    report = []
    for task in rollout.tasks:
        kept = [r for r in rows if r["task_index"] == task and r["success"]]
        kept.sort(key=lambda r: (r["init_state"], r["seed"]))
        tried = sum(r["task_index"] == task for r in rows)
        row = {"task": task, "tried": tried, "demos": len(kept), "file": None}
        if kept:
            demos = [episode_demo(run_dir.episode_file(r), r) for r in kept]
            settings = {"run_dir": str(rollout.run_dir), "seed": rollout.seed}
            attrs = file_attrs(rollout.suite, task, summary.get("policy") or {}, settings)
            path = save_demos(cfg.demo_path(task), demos, attrs)
            row.update(file=str(path), steps=int(sum(len(d) for d in demos)))
        report.append(row)
    return report


def add_parser(subparsers) -> argparse.ArgumentParser:
    from sim_worker.cli import add_rollout_options

    p = subparsers.add_parser(
        "record-demos",
        help="record demonstrations of the scripted expert as LIBERO-layout HDF5 files",
        description="Run the scripted expert (noise 0 unless --option noise=... is given) through the ordinary "
        "rollout and write the successful episodes of each task to <out>/<suite>_t<TT>_demo.hdf5 in the HDF5 layout "
        "of LIBERO's datasets (docs/diffusion_policy.md). Low-dimensional observations (proprioception and the "
        "task's object poses) always; camera images with --images.",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    add_rollout_options(p, optional_episode_files=False)
    p.add_argument("--episodes", type=int, default=50, help="episodes per task; the successful ones are kept")
    p.add_argument("--out", type=Path, default=Path("demos"), help="directory of the demonstration files")
    p.add_argument(
        "--jitter",
        type=float,
        default=0.0,
        metavar="STD",
        help="Gaussian noise of this standard deviation on the arm dimensions of every executed action (DART-style: "
        "the expert corrects the deviations and the labels stay its commands; the executed actions are kept)",
    )
    p.add_argument(
        "--placement-jitter",
        type=float,
        default=0.0,
        metavar="METRES",
        help="shift every movable object in the table plane by N(0, METRES) per axis (clipped at 2x) at each "
        "episode's start, before settling: demonstrations from more varied placements than the benchmark's 50",
    )
    p.add_argument(
        "--images",
        type=int,
        nargs="?",
        const=DEFAULT_IMAGE_SIZE,
        metavar="SIZE",
        help=f"also store agentview and wrist images, SIZE x SIZE (default {DEFAULT_IMAGE_SIZE}; slow on a CPU)",
    )
    return p


def run(args) -> int:
    from sim_worker.cli import run_rollout_job

    if args.backend == "scripted" and not any(o.strip().startswith("noise=") for o in args.option):
        args.option = [*args.option, "noise=0"]
    return run_rollout_job(
        "record-demos",
        "record",
        args,
        lambda rollout: RecordConfig(rollout=rollout, out_dir=args.out, image_size=args.images),
        lambda cfg: record_demos(cfg, progress=not args.no_progress),
        _report,
        RecordConfig,
    )


def _report(cfg: RecordConfig, report: list[dict]) -> int:
    from rich.table import Table

    from agentic_exec.job_cli import report_console

    rollout = cfg.rollout
    table = Table(title=f"demonstrations, {rollout.suite}")
    for name in ("task", "episodes", "kept", "steps", "file"):
        table.add_column(name)
    for row in report:
        table.add_row(
            str(row["task"]),
            str(row["tried"]),
            str(row["demos"]),
            str(row.get("steps", "-")),
            row["file"] or "[red]no successful episode[/red]",
        )
    out = report_console()
    out.print(table)
    out.print(f"episodes in {rollout.run_dir}; " + json.dumps({"policy": rollout.backend, **rollout.backend_options}))
    return 0 if all(r["file"] for r in report) else 1

"""`agentic-exec collect-references`: successful episodes of the frozen policy -> one reference
library file per policy x suite x task (docs/method.md#reference-libraries).

Episodes run in rounds through the ordinary rollout (same action server, workers, run
directory layout) until each task has `successes` successful episodes or `max_episodes` were
tried; only successes enter a library. A task that ends short of `successes` leaves a small
JSON record beside where its library would be (`unfilled_record`), so that `train` does not spend
another hour on a task its frozen policy never finishes; deleting the record asks for a retry.
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import os
from pathlib import Path
from typing import Any

from pydantic import Field

from agentic_exec.config import Config
from sim_worker.rollout import RolloutConfig, in_plan_order, run_rollout
from sim_worker.run_dir import RunDir

log = logging.getLogger(__name__)


class CollectConfig(Config):
    """A reference collection. `rollout` sets suite, tasks, backend, workers and the run dir."""

    rollout: RolloutConfig
    """The episodes: suite, tasks, backend, workers, run directory."""
    successes: int = 50
    """Successful episodes per task (the paper's N)."""
    max_episodes: int | None = None
    """Give up on a task after this many episodes; None = 4 x successes."""
    out_dir: Path = Path("references")
    """Directory of the library files."""
    quality_overrides: dict[str, Any] = Field(default_factory=dict)
    """QualityConfig fields to override (features, bins, calibration)."""

    def check(self) -> list[str]:
        if self.successes < 2:
            return [f"successes must be >= 2 (alpha is calibrated leave-one-out), got {self.successes}"]
        if self.max_episodes is not None and self.max_episodes < self.successes:
            return [f"max_episodes ({self.max_episodes}) must be >= successes ({self.successes})"]
        return []

    @property
    def episode_limit(self) -> int:
        return 4 * self.successes if self.max_episodes is None else self.max_episodes


def unfilled_record(out_dir: Path, policy: str, suite: str, task: int) -> Path:
    """Where a collection that could not fill this task's library says so: the library's file
    name with `.unfilled.json` in place of `.npz`."""
    from agentic_exec.method.references import library_filename

    return Path(out_dir) / (library_filename(policy, suite, task).removesuffix(".npz") + ".unfilled.json")


def read_unfilled(out_dir: Path, policy: str, suite: str, task: int) -> dict | None:
    """The record of an earlier collection that could not fill this task's library, or None
    (no record, or one that is not valid JSON: then the task is simply collected again)."""
    path = unfilled_record(out_dir, policy, suite, task)
    try:
        record = json.loads(path.read_text())
    except (OSError, ValueError):
        return None
    return {**record, "path": str(path)} if isinstance(record, dict) else None


def _successful_episodes(run_dir: Path, task: int) -> list[Path]:
    rows = []
    for sub in sorted(run_dir.glob("round*")):
        round_dir = RunDir(sub)
        planned = in_plan_order(sub, round_dir.read_episodes())
        rows += [round_dir.episode_file(r) for r in planned if r["task_index"] == task and r["success"]]
    return rows


def collect_references(cfg: CollectConfig, progress: bool = True) -> list[dict]:
    """Run the rounds and write the libraries; returns one report row per task."""
    from agentic_exec.method.quality import QualityConfig
    from agentic_exec.method.references import ReferenceLibrary
    from services.action_server.client import ActionClient
    from services.action_server.metadata import metadata_from_proto
    from services.local import local_services

    base = cfg.rollout.replace(save_episodes=True)  # the libraries are built from the episode files
    services = local_services(
        policy_server=base.policy_server, backend=base.backend, backend_options=base.backend_options
    )
    with services as endpoints:
        target = endpoints.policy_server
        with ActionClient(target, timeout_s=base.call_timeout_s) as client:
            meta = metadata_from_proto(client.metadata())
        attempted = dict.fromkeys(base.tasks, 0)
        found = dict.fromkeys(base.tasks, 0)
        round_index = 0
        while True:
            pending = [t for t in base.tasks if found[t] < cfg.successes and attempted[t] < cfg.episode_limit]
            if not pending:
                break
            # Ask for what is missing, inflated by the observed failure rate (at least 1 more).
            batch = {}
            for t in pending:
                rate = found[t] / attempted[t] if attempted[t] else 1.0
                want = math.ceil((cfg.successes - found[t]) / max(rate, 0.25))
                batch[t] = max(1, min(want, cfg.episode_limit - attempted[t]))
            for t in pending:
                round_cfg = base.replace(
                    tasks=[t],
                    episodes=batch[t],
                    first_episode=attempted[t],
                    policy_server=target,
                    run_dir=base.run_dir / f"round{round_index:02d}",
                )
                round_index += 1
                row = run_rollout(round_cfg, progress=progress)["per_task"].get(str(t), {"episodes": 0, "successes": 0})
                attempted[t] += row["episodes"]
                found[t] += row["successes"]
        quality = QualityConfig(**cfg.quality_overrides)
        report = []
        for t in base.tasks:
            episodes = _successful_episodes(base.run_dir, t)[: cfg.successes]
            row = {"task": t, "attempted": attempted[t], "successes": found[t], "library": None}
            if len(episodes) >= cfg.successes:
                lib = ReferenceLibrary.build(
                    episodes,
                    policy=meta.policy_name,
                    suite=base.suite,
                    task_index=t,
                    policy_version=meta.version,
                    config=quality,
                )
                lib.meta["policy_settings"] = dict(meta.settings)
                path = lib.save(cfg.out_dir)
                row.update(library=str(path), c=lib.c, alpha=lib.alpha, mean_length=lib.mean_length)
                unfilled_record(cfg.out_dir, meta.policy_name, base.suite, t).unlink(missing_ok=True)
            else:
                _write_unfilled(cfg, meta.policy_name, t, row)
            report.append(row)
        return report


def _write_unfilled(cfg: CollectConfig, policy: str, task: int, row: dict) -> None:
    path = unfilled_record(cfg.out_dir, policy, cfg.rollout.suite, task)
    path.parent.mkdir(parents=True, exist_ok=True)
    record = {
        "policy": policy,
        "suite": cfg.rollout.suite,
        "task": task,
        "successes": row["successes"],
        "attempted": row["attempted"],
        "needed": cfg.successes,
        "episodes": str(cfg.rollout.run_dir),
    }
    path.write_text(json.dumps(record, indent=1) + "\n")


def add_parser(subparsers) -> argparse.ArgumentParser:
    from sim_worker.cli import add_rollout_options

    p = subparsers.add_parser(
        "collect-references",
        help="build reference libraries from successful episodes of the frozen policy",
        description="Drive the frozen policy through the action server, keep successful episodes only, and write "
        "one versioned reference library per policy x suite x task (see docs/quality.md).",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    add_rollout_options(p, optional_episode_files=False)
    p.add_argument("--successes", type=int, default=50, help="successful episodes per task (the paper's N)")
    p.add_argument("--max-episodes", type=int, help="episodes per task before giving up (default 4 x --successes)")
    p.add_argument("--out", type=Path, default=Path("references"), help="directory of the library files")
    return p


def run(args) -> int:
    from sim_worker.cli import run_rollout_job

    return run_rollout_job(
        "collect-references",
        "collect",
        args,
        lambda rollout: CollectConfig(
            rollout=rollout, successes=args.successes, max_episodes=args.max_episodes, out_dir=args.out
        ),
        lambda cfg: collect_references(cfg, progress=not args.no_progress),
        _report,
        CollectConfig,
    )


def _report(cfg: CollectConfig, report: list[dict]) -> int:
    from rich.table import Table

    from agentic_exec.job_cli import report_console

    rollout = cfg.rollout
    table = Table(title=f"reference libraries, {rollout.suite}")
    for name in ("task", "tried", "successes", "mean length", "c", "alpha", "file"):
        table.add_column(name)
    for row in report:
        lib = row["library"]
        table.add_row(
            str(row["task"]),
            str(row["attempted"]),
            str(row["successes"]),
            f"{row['mean_length']:.0f}" if lib else "-",
            f"{row['c']:.3f}" if lib else "-",
            f"{row['alpha']:.3f}" if lib else "-",
            os.path.basename(lib) if lib else f"[red]too few successes (< {cfg.successes})[/red]",
        )
    out = report_console()
    out.print(table)
    out.print(f"libraries in {cfg.out_dir}; episodes in {rollout.run_dir}")
    missing = [r["task"] for r in report if not r["library"]]
    if missing:
        out.print(
            "a task without a library is recorded beside the libraries (*.unfilled.json): `train` runs it "
            "without one and does not collect it again; delete the record to retry"
        )
    return 1 if missing else 0

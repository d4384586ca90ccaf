"""`agentic-exec rollout`: LIBERO episodes in parallel worker processes, actions from an
action server, a progress bar, a per-task success table and a run directory.

Roles follow Sample Factory: the action server, the env workers and the coordinator are
separate; `workers=0` runs the same episodes in this process, for debugging and tests.
"""

from __future__ import annotations

import json
import logging
import math
import os
import time
from collections import Counter
from pathlib import Path
from typing import Any

from pydantic import Field, model_validator

from agentic_exec.config import Config
from agentic_exec.contract import RECOVERY_MODE_NAMES
from agentic_exec.logs import NOTICE
from agentic_exec.suites import STEP_BUDGETS, check_suite, init_state_of
from services.action_server.backend import check_backend
from sim_worker.disturbance import DisturbanceConfig
from sim_worker.episode import EpisodeSpec, episode_seed, run_episode
from sim_worker.run_dir import RunDir, default_run_dir

log = logging.getLogger(__name__)


class RolloutConfig(Config):
    """A rollout run."""

    suite: str = "libero_spatial"
    """LIBERO suite."""
    tasks: list[int] = Field(default_factory=lambda: list(range(10)))
    """Task indices."""
    episodes: int = 5
    """Episodes per task; episode e starts from the benchmark's initial state `init_state_of(e)` (e mod 50)."""
    disturbance: DisturbanceConfig = Field(default_factory=DisturbanceConfig)
    """The disturbance setting (disabled: the standard setting)."""
    workers: int = Field(default_factory=lambda: min(4, os.cpu_count() or 1))
    """Parallel simulation worker processes (default: the cores, at most 4); 0 runs every episode in this process."""
    policy_server: str | None = None
    """HOST:PORT of a running action server, or another policy server: openpi://HOST:PORT, openvla://HOST:PORT,
    lerobot:///PATH (docs/adapters.md); None starts an action server in this process."""
    backend: str = "scripted"
    """Backend of the action server started here."""
    backend_options: dict[str, Any] = Field(default_factory=dict)
    """Its options, e.g. {"noise": 0}."""
    seed: int = 0
    """Base seed of disturbances and policy noise; episode seeds follow from it."""
    run_dir: Path = None  # type: ignore[assignment]  # filled in by _default_run_dir
    """Output directory (default runs/<time>-rollout-<suite>)."""
    call_timeout_s: float = 10.0
    """Deadline of every call to the action server, seconds."""
    reconnect_s: float = Field(default=60.0, gt=0)
    """Seconds a worker waits for an action server or supervisor that went away (restarting the episode it was
    running) or that is not up yet, before the run fails."""
    worker_restarts: int = Field(default=10, ge=0)
    """Worker processes that died without reporting (killed) are replaced, at most this many times per run."""
    save_episodes: bool = True
    """Write one .npz per episode."""
    max_steps: int | None = None
    """Step budget override (smoke tests); None = the suite's budget."""
    first_episode: int = 0
    """Index of the first episode of each task (later rounds go on from here)."""
    round_robin: int = Field(default=0, ge=0)
    """0: jobs of one task each, task after task. N > 0: jobs of N consecutive episodes of one task,
    dealt round-robin over the tasks (the first N of every task, then the next N of every task),
    so a run stopped early (training to a budget) has drawn every task alike."""
    supervisor: str | None = None
    """Agentic policy supervising execution: "always-execute", "threshold", a checkpoint path or "oracle" (a
    diagnostic on privileged simulator facts, docs/oracle.md);
    None runs the frozen policy alone. A supervisor is started here unless supervisor_server."""
    supervisor_server: str | None = None
    """HOST:PORT of a running supervisor."""
    recovery: dict[str, Any] = Field(default_factory=dict)
    """RecoveryConfig fields for the supervisor started here, e.g. {"gripper": "as-before"} (the gripper
    during a rollback as the policy had it at the target; default open); a supervisor_server has its own."""
    references_dir: Path | None = None
    """Reference libraries for q_global (collect-references writes them); None: q_global stays 1."""
    explore: bool = False
    """Training episodes: the supervisor samples modes and the critic's privileged state is sent."""
    trainer: str | None = None
    """HOST:PORT of a trainer for the supervisor started here (training)."""
    save_facts: bool = False
    """Keep the simulator's oracle facts of every step in the episode files (`oracle_facts`; with a
    supervisor), as explore does; `agentic-exec eval` labels its decisions from them."""
    record: bool = False
    """Keep every step's demonstration observation and simulator state in the episode files
    (`agentic-exec record-demos`)."""
    record_cameras: dict[str, tuple[int, int]] = Field(default_factory=dict)
    """Cameras rendered for the recording besides those the policy asks for (camera -> (height, width))."""

    def __init__(self, **data: Any):
        # TaskSelectionError, not a ValidationError: callers tell a bad selection from bad settings
        check_suite(data.get("suite", "libero_spatial"))
        super().__init__(**data)

    @model_validator(mode="before")
    @classmethod
    def _default_run_dir(cls, data: Any) -> Any:
        if isinstance(data, dict) and data.get("run_dir") is None:
            data = {**data, "run_dir": default_run_dir("rollout", data.get("suite", "libero_spatial"))}
        return data

    def check(self) -> list[str]:
        problems = []
        if not self.tasks:
            problems.append("no tasks selected")
        if self.episodes <= 0:
            problems.append(f"episodes must be > 0, got {self.episodes}")
        if self.max_steps is not None and self.max_steps <= 0:
            problems.append(f"max_steps must be > 0, got {self.max_steps}")
        if self.workers < 0:
            problems.append(f"workers must be >= 0, got {self.workers}")
        problems += recovery_problems(self.recovery)
        if self.policy_server is None:
            try:
                check_backend(self.backend)
            except ValueError as exc:
                problems.append(str(exc))
        else:
            from services.adapters import parse_target

            try:
                parse_target(self.policy_server)
            except ValueError as exc:
                problems.append(str(exc))
        return problems


def recovery_problems(recovery: dict[str, Any]) -> list[str]:
    """What is wrong with `recovery` as RecoveryConfig fields (one line)."""
    from pydantic import ValidationError

    from agentic_exec.method.recovery import RecoveryConfig
    from agentic_exec.settings_cli import describe_validation_error

    try:
        RecoveryConfig(**recovery)
    except ValidationError as exc:
        return [f"recovery: {describe_validation_error(exc)}"]
    return []


def plan_jobs(cfg: RolloutConfig) -> list[list[EpisodeSpec]]:
    """Group episodes into jobs of one task each, so a worker builds an env once per job.

    A task is split into several jobs only when there are fewer tasks than workers, or into
    blocks of `round_robin` episodes dealt over the tasks in turn.
    """
    if cfg.round_robin:
        return round_robin_jobs(cfg.suite, cfg.tasks, cfg.seed, cfg.first_episode, cfg.episodes, cfg.round_robin)
    splits = max(1, math.ceil(max(cfg.workers, 1) / len(cfg.tasks)))
    jobs = []
    for task in cfg.tasks:
        specs = _task_specs(cfg.suite, task, cfg.seed, cfg.first_episode, cfg.episodes)
        size = math.ceil(len(specs) / splits)
        jobs.extend(specs[i : i + size] for i in range(0, len(specs), size))
    return jobs


def round_robin_jobs(
    suite: str, tasks: list[int], seed: int, first: int, episodes: int, block: int
) -> list[list[EpisodeSpec]]:
    """Episodes first .. first + episodes - 1 of every task, in jobs of `block` episodes of one
    task, in turn over `tasks`: the task draw of training across tasks, uniform and fixed by the
    plan (the episodes' seeds follow from `seed` as in any rollout)."""
    per_task = [_task_specs(suite, task, seed, first, episodes) for task in tasks]
    return [
        specs[start : start + block]
        for start in range(0, episodes, block)
        for specs in per_task
        if specs[start : start + block]
    ]


def in_plan_order(run_dir: Path, rows: list[dict]) -> list[dict]:
    """A run's episode rows (its episodes.jsonl, in the order its workers finished them) in the
    order the run planned them. Whatever takes the first N successes of a run (a reference
    library) or learns from its episodes in order (imitation data) then gives the same result
    with any number of workers. Rows the plan does not know keep their order, after the rest."""
    cfg = json.loads(RunDir(run_dir).config.read_text())
    order: dict[str, int] = {}
    for task in cfg["tasks"]:
        for spec in _task_specs(
            cfg["suite"], task, cfg["seed"], int(cfg.get("first_episode", 0)), int(cfg["episodes"])
        ):
            order.setdefault(spec.episode_id, len(order))
    return sorted(rows, key=lambda row: order.get(row["episode_id"], len(order)))


def _task_specs(suite: str, task: int, seed: int, first: int, episodes: int) -> list[EpisodeSpec]:
    """Episodes first .. first + episodes - 1 of one task, in plan order."""
    return [
        EpisodeSpec(suite, task, init_state_of(e), episode_seed(seed, suite, task, e))
        for e in range(first, first + episodes)
    ]


def _connect(target: str, timeout_s: float, ready_timeout_s: float):
    """The policy at `target`: our ActionServer (HOST:PORT, waited for up to `ready_timeout_s`) or
    an adapter (openpi://, openvla://, lerobot://)."""
    from services.adapters import backend_for_target

    return backend_for_target(target, timeout_s=timeout_s, ready_timeout_s=ready_timeout_s)


def run_jobs(worker_id: int, target: str, jobs, cfg: RolloutConfig, emit, supervisor_target: str | None = None) -> None:
    """Run jobs one after another, emitting ("startup"|"episode", payload) events.

    An episode interrupted by a lost action server or supervisor is run again from its start
    once they answer (sim_worker.reconnect); only finished episodes are saved and emitted."""
    from sim_worker.env import LiberoEnv, LiberoEnvConfig
    from sim_worker.reconnect import run_surviving
    from sim_worker.supervision import SupervisorLink

    t0 = time.perf_counter()
    source = _connect(target, cfg.call_timeout_s, cfg.reconnect_s)
    link = None
    try:
        meta = source.metadata()
        link = (
            SupervisorLink(supervisor_target, cfg.call_timeout_s, ready_timeout_s=cfg.reconnect_s)
            if supervisor_target
            else None
        )
    except BaseException:
        source.close()
        raise
    connect_s = time.perf_counter() - t0

    def wait_for_services(timeout_s: float) -> None:
        source.client.wait_ready(timeout_s=timeout_s)
        if link is not None:
            link.wait_ready(timeout_s)

    env, env_task = None, None
    try:
        for job in jobs:
            for spec in job:
                if env_task != spec.task_index:
                    if env is not None:
                        env.close()
                    env = LiberoEnv(
                        LiberoEnvConfig.for_policy(
                            meta, spec.suite, spec.task_index, cameras=cfg.record_cameras, max_steps=cfg.max_steps
                        )
                    )
                    env_task = spec.task_index
                    policy = {
                        "backend": meta.backend,
                        "name": meta.policy_name,
                        "version": meta.version,
                        "description": meta.description,
                    }
                    emit("startup", {"worker": worker_id, "connect_s": connect_s, "policy": policy, **env.timings})
                record = run_surviving(
                    lambda spec=spec, env=env: run_episode(
                        env,
                        source,
                        spec,
                        cfg.disturbance,
                        supervisor=link,
                        explore=cfg.explore,
                        record=cfg.record,
                        save_facts=cfg.save_facts,
                    ),
                    wait_for_services,
                    cfg.reconnect_s,
                    f"episode {spec.episode_id}",
                )
                if cfg.save_episodes:
                    record.save(RunDir(cfg.run_dir).episodes)
                if emit("episode", record.summary()):
                    raise _Stop()
    finally:
        if env is not None:
            env.close()
        if link is not None:
            link.close()
        source.close()


class RolloutError(RuntimeError):
    """A worker failed; the message carries its error."""


def run_rollout(cfg: RolloutConfig, progress: bool = True, until=None) -> dict:
    """Run every planned episode and write the run directory; returns the summary.

    `until()`, when given, is asked after every finished episode; once it returns True the run
    stops (workers are stopped; their unfinished episodes are discarded, never counted)."""
    from tqdm import tqdm

    from services.local import local_services

    run_dir = RunDir(cfg.run_dir).create()
    jobs = plan_jobs(cfg)
    total = sum(len(j) for j in jobs)
    results, jobs = resume(cfg, run_dir, jobs)
    startups = []
    with local_services(
        policy_server=cfg.policy_server,
        backend=cfg.backend,
        backend_options=cfg.backend_options,
        supervisor=cfg.supervisor,
        supervisor_server=cfg.supervisor_server,
        references_dir=cfg.references_dir,
        trainer=cfg.trainer,
        recovery=cfg.recovery,
    ) as endpoints:
        target, supervisor_target = endpoints.policy_server, endpoints.supervisor_server
        run_dir.write_json(
            run_dir.config, {**cfg.to_dict(), "policy_server": target, "supervisor_server": supervisor_target}
        )
        episodes_log = run_dir.episodes_log.open("a")
        bar = tqdm(
            total=total,
            initial=len(results),
            desc=f"{cfg.suite} rollout",
            unit="ep",
            disable=not progress,
            dynamic_ncols=True,
        )
        t0 = time.perf_counter()

        def on_event(kind, payload) -> bool:
            if kind == "startup":
                startups.append(payload)
            elif kind == "episode":
                results.append(payload)
                episodes_log.write(json.dumps(payload) + "\n")
                episodes_log.flush()
                bar.update(1)
                bar.set_postfix(success=f"{sum(r['success'] for r in results) / len(results):.0%}")
                return until is not None and until()
            return False

        try:
            if not jobs:
                pass
            elif cfg.workers == 0:
                try:
                    run_jobs(0, target, jobs, cfg, on_event, supervisor_target)
                except _Stop:
                    pass
                except Exception as exc:  # the same report a worker process gives
                    raise RolloutError(f"{type(exc).__name__}: {exc} (action server {target})") from exc
            else:
                _run_parallel(cfg, target, supervisor_target, jobs, on_event)
        finally:
            bar.close()
            episodes_log.close()
    summary = summarize(cfg, results, startups, time.perf_counter() - t0)
    run_dir.write_json(run_dir.summary, summary)
    return summary


#: Settings that decide which episodes a run holds and how they ran; a resumed run must match them.
RUN_IDENTITY = (
    "suite", "seed", "disturbance", "max_steps", "explore", "supervisor", "backend_options", "record", "recovery",
)  # fmt: skip


def resume(cfg: RolloutConfig, run_dir: RunDir, jobs: list[list[EpisodeSpec]]) -> tuple[list[dict], list]:
    """(episodes already finished in `run_dir`, the jobs left to run).

    A run directory whose episodes.jsonl holds rows is resumed: planned episodes found there
    (by episode id; seeds are the same on every run, see episode_seed) are kept and not run
    again. A torn last line (the run was killed while writing it) is dropped; the log is
    rewritten with the kept rows so appends start on a fresh line. RolloutError when the
    directory holds a run with other settings."""
    if not run_dir.episodes_log.exists():
        return [], jobs
    if run_dir.config.exists():
        try:
            before = json.loads(run_dir.config.read_text())
        except json.JSONDecodeError:
            before = {}
        now = cfg.to_dict()
        changed = [k for k in RUN_IDENTITY if k in before and before[k] != now[k]]
        if changed:
            raise RolloutError(
                f"{run_dir.path} holds a run with other settings ({', '.join(changed)}); "
                "resume it with the same settings or choose another --run-dir"
            )
    planned = {s.episode_id for job in jobs for s in job}
    rows: dict[str, dict] = {}
    for line in run_dir.episodes_log.read_text().splitlines():
        try:
            row = json.loads(line)
        except json.JSONDecodeError:
            continue
        if isinstance(row, dict) and "episode_id" in row:
            rows.setdefault(row["episode_id"], row)
    # Every intact row stays in the log (also ones this plan does not hold); only planned ones count.
    tmp = run_dir.episodes_log.with_suffix(".jsonl.tmp")
    tmp.write_text("".join(json.dumps(r) + "\n" for r in rows.values()))
    os.replace(tmp, run_dir.episodes_log)
    kept = {k: r for k, r in rows.items() if k in planned}
    if kept:
        log.info("resuming %s: %d of %d episodes already finished", run_dir.path, len(kept), len(planned), extra=NOTICE)
    left = [[s for s in job if s.episode_id not in kept] for job in jobs]
    return list(kept.values()), [job for job in left if job]


class _Stop(Exception):
    """`until()` said stop (in-process runs)."""


def _run_parallel(cfg: RolloutConfig, target: str, supervisor_target: str | None, jobs, on_event) -> None:
    from sim_worker.worker_pool import PoolError, run_pool

    try:
        run_pool(jobs, cfg.workers, (target, supervisor_target, cfg), on_event, max_restarts=cfg.worker_restarts)
    except PoolError as exc:
        raise RolloutError(f"{exc} (action server {target})") from exc


def summarize(cfg: RolloutConfig, results: list[dict], startups: list[dict], wall_s: float) -> dict:
    """Per-task and overall success, episode lengths and timing figures."""
    per_task = {}
    for task in cfg.tasks:
        rows = [r for r in results if r["task_index"] == task]
        if not rows:
            continue
        per_task[str(task)] = {
            "episodes": len(rows),
            "successes": sum(r["success"] for r in rows),
            "success_rate": sum(r["success"] for r in rows) / len(rows),
            "mean_steps": sum(r["steps"] for r in rows) / len(rows),
            "disturbed": sum(r["disturbed_at"] is not None for r in rows),
            "recoveries": {m: sum(r["recoveries"][m] for r in rows) for m in RECOVERY_MODE_NAMES},
        }
    steps = sum(r["steps"] for r in results)
    busy = sum(r["timings"]["loop_s"] for r in results)  # control loop only: no reset, no settle
    n = len(results)
    return {
        "suite": cfg.suite,
        "budget": cfg.max_steps or STEP_BUDGETS[cfg.suite],
        "episodes": n,
        "successes": sum(r["success"] for r in results),
        "success_rate": sum(r["success"] for r in results) / n if n else 0.0,
        "per_task": per_task,
        "policy": startups[0].get("policy") if startups else None,
        "supervisor": cfg.supervisor or cfg.supervisor_server,
        "recoveries": {m: sum(r["recoveries"][m] for r in results) for m in RECOVERY_MODE_NAMES},
        #: How the failures ended (EpisodeRecord.failure), most frequent first.
        "failures": dict(
            Counter(r.get("failure") or "unclassified" for r in results if not r["success"]).most_common()
        ),
        "wall_s": wall_s,
        "steps_per_s_per_worker": steps / busy if busy else 0.0,
        "steps_per_s_total": steps / wall_s if wall_s else 0.0,
        "mean_reset_s": sum(r["timings"]["reset_s"] for r in results) / n if n else 0.0,
        "worker_startup": startups,
        "run_dir": str(cfg.run_dir),
    }

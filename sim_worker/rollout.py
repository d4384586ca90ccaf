"""`agentic-exec rollout`: LIBERO episodes in parallel worker processes, actions from an
action server, a progress bar, a per-task success table and a run directory.

Roles follow Sample Factory: the action server, the env workers and the coordinator are
separate; `workers=0` runs the same episodes in this process, for debugging and tests.
"""

from __future__ import annotations

import json
import logging
import math
import multiprocessing as mp
import os
import queue
import time
import traceback
from dataclasses import asdict, dataclass, field
from datetime import datetime
from pathlib import Path

from agentic_exec.contract import RECOVERY_MODE_NAMES
from agentic_exec.suites import STEP_BUDGETS, check_suite
from services.action_server.backend import known_backends
from sim_worker.disturbance import DisturbanceConfig
from sim_worker.episode import EpisodeSpec, episode_seed, run_episode

log = logging.getLogger(__name__)


@dataclass
class RolloutConfig:
    """A rollout run. Validated on construction."""

    suite: str = "libero_spatial"
    tasks: list[int] = field(default_factory=lambda: list(range(10)))
    #: Episodes per task; episode e starts from the benchmark's initial state e mod 50.
    episodes: int = 5
    disturbance: DisturbanceConfig = field(default_factory=DisturbanceConfig)
    #: Worker processes; 0 runs every episode in this process.
    workers: int = 2
    #: HOST:PORT of a running action server; None starts one in this process.
    policy_server: str | None = None
    backend: str = "scripted"
    backend_options: dict = field(default_factory=dict)
    seed: int = 0
    run_dir: Path | None = None
    #: Deadline of every call to the action server, seconds.
    call_timeout_s: float = 10.0
    save_episodes: bool = True
    #: Step budget override (smoke tests); None = the suite's budget.
    max_steps: int | None = None
    #: Index of the first episode of each task (later rounds of collect-references go on from here).
    first_episode: int = 0
    #: Agentic policy supervising execution: "always-execute", "threshold" or a checkpoint path;
    #: None runs the frozen policy alone. A supervisor is started here unless supervisor_server.
    supervisor: str | None = None
    #: HOST:PORT of a running supervisor.
    supervisor_server: str | None = None
    #: Reference libraries for q_global (collect-references writes them); None: q_global stays 1.
    references_dir: Path | None = None

    def __post_init__(self):
        check_suite(self.suite)
        if not self.tasks:
            raise ValueError("no tasks selected")
        if self.episodes <= 0:
            raise ValueError(f"--episodes must be > 0, got {self.episodes}")
        if self.max_steps is not None and self.max_steps <= 0:
            raise ValueError(f"--max-steps must be > 0, got {self.max_steps}")
        if self.workers < 0:
            raise ValueError(f"--workers must be >= 0, got {self.workers}")
        if self.policy_server is None and self.backend not in known_backends():
            raise ValueError(f"unknown backend {self.backend!r}; known backends: {', '.join(known_backends())}")
        if self.run_dir is None:
            stamp = datetime.now().strftime("%Y%m%d-%H%M%S")
            self.run_dir = Path("runs") / f"{stamp}-rollout-{self.suite}"
        self.run_dir = Path(self.run_dir)


def plan_jobs(cfg: RolloutConfig) -> list[list[EpisodeSpec]]:
    """Group episodes into jobs of one task each, so a worker builds an env once per job.

    A task is split into several jobs only when there are fewer tasks than workers.
    """
    splits = max(1, math.ceil(max(cfg.workers, 1) / len(cfg.tasks)))
    jobs = []
    for task in cfg.tasks:
        specs = [
            EpisodeSpec(cfg.suite, task, e % 50, episode_seed(cfg.seed, cfg.suite, task, e))
            for e in range(cfg.first_episode, cfg.first_episode + cfg.episodes)
        ]
        size = math.ceil(len(specs) / splits)
        jobs.extend(specs[i : i + size] for i in range(0, len(specs), size))
    return jobs


def _connect(target: str, timeout_s: float):
    from services.action_server.client import RemoteBackend

    return RemoteBackend(target, timeout_s=timeout_s)


def run_jobs(worker_id: int, target: str, jobs, cfg: RolloutConfig, emit, supervisor_target: str | None = None) -> None:
    """Run jobs one after another, emitting ("startup"|"episode", payload) events."""
    from sim_worker.env import LiberoEnv, LiberoEnvConfig
    from sim_worker.supervision import SupervisorLink

    t0 = time.perf_counter()
    source = _connect(target, cfg.call_timeout_s)
    meta = source.metadata()
    link = SupervisorLink(supervisor_target, cfg.call_timeout_s) if supervisor_target else None
    connect_s = time.perf_counter() - t0
    env, env_task = None, None
    for job in jobs:
        for spec in job:
            if env_task != spec.task_index:
                if env is not None:
                    env.close()
                env = LiberoEnv(
                    LiberoEnvConfig(
                        spec.suite,
                        spec.task_index,
                        cameras=dict(meta.cameras),
                        privileged=meta.requires_privileged_state,
                        max_steps=cfg.max_steps,
                    )
                )
                env_task = spec.task_index
                emit("startup", {"worker": worker_id, "connect_s": connect_s, **env.timings})
            record = run_episode(env, source, spec, cfg.disturbance, supervisor=link)
            if cfg.save_episodes:
                record.save(cfg.run_dir / "episodes")
            emit("episode", record.summary())
    if env is not None:
        env.close()
    if link is not None:
        link.close()
    source.close()


def _worker_main(
    worker_id: int, target: str, supervisor_target: str | None, cfg: RolloutConfig, jobs: mp.Queue, events: mp.Queue
) -> None:
    logging.basicConfig(level=logging.WARNING)
    t0 = time.perf_counter()
    import libero.libero.envs  # noqa: F401 - timed: LIBERO, robosuite and MuJoCo import (sim_worker.env, imported with this module, quiets robosuite first)

    import_s = time.perf_counter() - t0

    def emit(kind, payload):
        if kind == "startup":
            payload["import_s"] = import_s
        events.put((kind, payload))

    def pending():
        while True:
            try:
                yield jobs.get_nowait()
            except queue.Empty:
                return

    try:
        # One connection and one env per task for the worker's whole life, not per job.
        run_jobs(worker_id, target, pending(), cfg, emit, supervisor_target)
    except BaseException as exc:  # reported to the coordinator, which stops the run
        events.put(
            ("error", {"worker": worker_id, "error": f"{type(exc).__name__}: {exc}", "trace": traceback.format_exc()})
        )
    finally:
        events.put(("done", {"worker": worker_id}))


class RolloutError(RuntimeError):
    """A worker failed; the message carries its error."""


def run_rollout(cfg: RolloutConfig, progress: bool = True) -> dict:
    """Run every planned episode and write the run directory; returns the summary."""
    from tqdm import tqdm

    cfg.run_dir.mkdir(parents=True, exist_ok=True)
    server = None
    target = cfg.policy_server
    if target is None:
        from services.action_server.server import ServerConfig, start_server

        server = start_server(ServerConfig(port=0, backend=cfg.backend, backend_options=cfg.backend_options))
        target = f"127.0.0.1:{server.port}"
    supervisor = None
    supervisor_target = cfg.supervisor_server
    if cfg.supervisor is not None and supervisor_target is None:
        from services.supervisor.server import SupervisorSettings, start_supervisor

        try:
            supervisor = start_supervisor(
                SupervisorSettings(port=0, rest_port=0, policy=cfg.supervisor, references_dir=cfg.references_dir)
            )
        except Exception:
            if server is not None:
                server.stop()
            raise
        supervisor_target = f"127.0.0.1:{supervisor.port}"
        log.warning("supervisor (%s) live page: %s/", cfg.supervisor, supervisor.rest.url)
    jobs = plan_jobs(cfg)
    total = sum(len(j) for j in jobs)
    results, startups = [], []
    _write_json(
        cfg.run_dir / "config.json",
        {**_jsonable(asdict(cfg)), "policy_server": target, "supervisor_server": supervisor_target},
    )
    episodes_log = (cfg.run_dir / "episodes.jsonl").open("w")
    bar = tqdm(total=total, desc=f"{cfg.suite} rollout", unit="ep", disable=not progress, dynamic_ncols=True)
    t0 = time.perf_counter()

    def on_event(kind, payload):
        if kind == "startup":
            startups.append(payload)
        elif kind == "episode":
            results.append(payload)
            episodes_log.write(json.dumps(payload) + "\n")
            episodes_log.flush()
            bar.update(1)
            bar.set_postfix(success=f"{sum(r['success'] for r in results) / len(results):.0%}")

    try:
        if cfg.workers == 0:
            try:
                run_jobs(0, target, jobs, cfg, on_event, supervisor_target)
            except Exception as exc:  # the same report a worker process gives
                raise RolloutError(f"{type(exc).__name__}: {exc} (action server {target})") from exc
        else:
            _run_parallel(cfg, target, supervisor_target, jobs, on_event)
    finally:
        bar.close()
        episodes_log.close()
        if server is not None:
            server.stop()
        if supervisor is not None:
            supervisor.stop()
    summary = summarize(cfg, results, startups, time.perf_counter() - t0)
    _write_json(cfg.run_dir / "summary.json", summary)
    return summary


def _run_parallel(cfg: RolloutConfig, target: str, supervisor_target: str | None, jobs, on_event) -> None:
    # spawn, not fork: the parent holds gRPC threads, which do not survive a fork.
    ctx = mp.get_context("spawn")
    job_queue, events = ctx.Queue(), ctx.Queue()
    for job in jobs:
        job_queue.put(job)
    n = min(cfg.workers, len(jobs))
    procs = [
        ctx.Process(target=_worker_main, args=(i, target, supervisor_target, cfg, job_queue, events), daemon=True)
        for i in range(n)
    ]
    for p in procs:
        p.start()
    done, error = 0, None
    try:
        while done < n:
            try:
                kind, payload = events.get(timeout=1.0)
            except queue.Empty:
                if not any(p.is_alive() for p in procs):
                    error = error or {"error": "all workers exited without reporting (killed?)", "trace": ""}
                    break
                continue
            if kind == "done":
                done += 1
            elif kind == "error":
                error = error or payload
                for p in procs:
                    p.terminate()
                break
            else:
                on_event(kind, payload)
    finally:
        for p in procs:
            p.join(timeout=5)
            if p.is_alive():
                p.kill()
    if error:
        log.debug("worker trace:\n%s", error.get("trace", ""))
        raise RolloutError(f"{error['error']} (action server {target})")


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
        "supervisor": cfg.supervisor or cfg.supervisor_server,
        "recoveries": {m: sum(r["recoveries"][m] for r in results) for m in RECOVERY_MODE_NAMES},
        "wall_s": wall_s,
        "steps_per_s_per_worker": steps / busy if busy else 0.0,
        "steps_per_s_total": steps / wall_s if wall_s else 0.0,
        "mean_reset_s": sum(r["timings"]["reset_s"] for r in results) / n if n else 0.0,
        "worker_startup": startups,
        "run_dir": str(cfg.run_dir),
    }


def _jsonable(value):
    if isinstance(value, dict):
        return {k: _jsonable(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_jsonable(v) for v in value]
    if isinstance(value, Path):
        return str(value)
    return value


def _write_json(path: Path, data: dict) -> None:
    tmp = path.with_suffix(".tmp")
    tmp.write_text(json.dumps(_jsonable(data), indent=2))
    os.replace(tmp, path)

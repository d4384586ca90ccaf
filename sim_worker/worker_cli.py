"""`agentic-exec worker`: one simulation worker that runs episodes against remote services until
stopped -- the sim-worker service of docker compose and `agentic-exec up`.

It reuses the rollout's worker loop (`sim_worker.rollout.run_jobs`): the same environment, the
same episode restart when the action server or supervisor goes away, the same run directory
layout, under <run dir>/<worker id>. Scaled replicas are identical: each names itself from its
host name, process id and a random suffix (SupervisorLink's worker id), and draws its episode
seeds from that name unless --seed is given, so replicas never run the same training episodes.
SIGTERM or SIGINT ends it with exit status 0; the episode it was running is discarded.
"""

from __future__ import annotations

import argparse
import itertools
import json
import logging
import signal
import sys
import zlib
from pathlib import Path

from agentic_exec.suites import SUITES

#: Episodes of one task run back to back (one environment build per block).
BLOCK = 10


class _Stopped(BaseException):
    """SIGTERM / SIGINT: stop after cleaning up."""


def add_parser(subparsers) -> argparse.ArgumentParser:
    p = subparsers.add_parser(
        "worker",
        help="run LIBERO episodes against a running action server (and supervisor) until stopped",
        description="A simulation worker for deployments: episodes of the selected tasks, one after another, with "
        "actions from --policy-server and, with --supervisor-server, supervised (training episodes with --explore). "
        "Waits for the services (--reconnect seconds) and restarts an episode they interrupt. SIGTERM/SIGINT: exit 0.",
    )
    p.add_argument("--policy-server", metavar="HOST:PORT", required=True, help="the action server")
    p.add_argument("--supervisor-server", metavar="HOST:PORT", help="the supervisor (none: the frozen policy alone)")
    p.add_argument("--explore", action="store_true", help="training episodes: the supervisor samples modes")
    p.add_argument("--suite", default="libero_spatial", choices=SUITES, help="LIBERO suite")
    p.add_argument("--tasks", default="0", help="task indices: '0-9', '0,3,7' or 'all'")
    p.add_argument("--episodes", type=int, help="episodes per task, then exit 0 (default: until stopped)")
    p.add_argument("--seed", type=int, help="base seed of the episodes (default: from the worker's identity)")
    p.add_argument("--disturb", action="store_true", help="inject one action disturbance per episode")
    p.add_argument("--max-steps", type=int, help="step budget per episode (default: the suite's)")
    p.add_argument("--call-timeout", type=float, default=10.0, help="deadline of every call, seconds")
    p.add_argument(
        "--reconnect", type=float, default=60.0, metavar="SECONDS", help="how long to wait for a service that is away"
    )
    p.add_argument("--run-dir", type=Path, default=Path("runs/workers"), help="episodes go to RUN_DIR/<worker id>/")
    p.add_argument("--no-save-episodes", action="store_true", help="skip the per-episode .npz files")
    return p


def _jobs(cfg, seed: int, episodes: int | None):
    from agentic_exec.suites import init_state_of
    from sim_worker.episode import EpisodeSpec, episode_seed

    blocks = itertools.count() if episodes is None else range(-(-episodes // BLOCK))
    for block in blocks:
        for task in cfg.tasks:
            last = (block + 1) * BLOCK if episodes is None else min((block + 1) * BLOCK, episodes)
            yield [
                EpisodeSpec(cfg.suite, task, init_state_of(e), episode_seed(seed, cfg.suite, task, e))
                for e in range(block * BLOCK, last)
            ]


def run(args: argparse.Namespace) -> int:
    from agentic_exec.suites import TaskSelectionError, parse_task_range
    from sim_worker.disturbance import DisturbanceConfig
    from sim_worker.rollout import RolloutConfig, run_jobs
    from sim_worker.run_dir import RunDir
    from sim_worker.supervision import default_worker_id

    logging.basicConfig(level=logging.WARNING, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    worker_id = default_worker_id()
    try:
        if args.episodes is not None and args.episodes <= 0:
            raise ValueError(f"--episodes must be > 0, got {args.episodes}")
        cfg = RolloutConfig(
            suite=args.suite,
            tasks=parse_task_range(args.tasks),
            workers=0,
            policy_server=args.policy_server,
            supervisor_server=args.supervisor_server,
            explore=args.explore,
            disturbance=DisturbanceConfig(enabled=args.disturb),
            max_steps=args.max_steps,
            call_timeout_s=args.call_timeout,
            reconnect_s=args.reconnect,
            run_dir=args.run_dir / worker_id,
            save_episodes=not args.no_save_episodes,
        )
    except (ValueError, TaskSelectionError) as exc:
        print(f"agentic-exec worker: error: {exc}", file=sys.stderr)
        return 2
    seed = args.seed if args.seed is not None else zlib.crc32(worker_id.encode())
    run_dir = RunDir(cfg.run_dir).create()
    run_dir.write_json(run_dir.config, {**cfg.to_dict(), "worker_id": worker_id, "seed": seed})

    def stop(signum, _frame):
        raise _Stopped()

    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, stop)
    done = 0
    with run_dir.episodes_log.open("a") as log_file:

        def emit(kind, payload) -> bool:
            nonlocal done
            if kind == "episode":
                done += 1
                log_file.write(json.dumps(payload) + "\n")
                log_file.flush()
                print(
                    f"worker {worker_id}: episode {payload['episode_id']} "
                    f"{'success' if payload['success'] else payload['end_reason']} in {payload['steps']} steps",
                    file=sys.stderr,
                    flush=True,
                )
            return False

        print(f"worker {worker_id} running episodes into {run_dir.path}", file=sys.stderr, flush=True)
        try:
            run_jobs(0, cfg.policy_server, _jobs(cfg, seed, args.episodes), cfg, emit, cfg.supervisor_server)
        except _Stopped:
            print(f"worker {worker_id}: stopped after {done} episodes", file=sys.stderr)
            return 0
        except Exception as exc:  # a service that never came back, or a bad selection
            print(f"agentic-exec worker: error: {type(exc).__name__}: {exc}", file=sys.stderr)
            return 1
    return 0

"""Episodes per hour of `agentic-exec rollout` with 1 and with 2 simulation worker processes
(target: 2 workers >= 1.7x 1 worker on 2 cores), in one run so both see the same machine.

Both arms run the same episodes (tasks, initial states, seeds) through the same in-process
action server; wall-clock time of the whole run, worker start-up included, and of the
episodes alone (from the first episode's start to the last one's end, summed per worker).

    python benchmarks/bench_workers.py --tasks 0-1 --episodes 4
"""

from __future__ import annotations

import argparse
import logging
import sys
import tempfile
from pathlib import Path

from agentic_exec.suites import parse_task_range
from sim_worker.rollout import RolloutConfig, run_rollout


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--suite", default="libero_spatial")
    parser.add_argument("--tasks", default="0-1")
    parser.add_argument("--episodes", type=int, default=4, help="episodes per task")
    parser.add_argument("--backend", default="scripted")
    args = parser.parse_args()
    logging.basicConfig(level=logging.WARNING)
    rows = {}
    with tempfile.TemporaryDirectory() as tmp:
        for workers in (1, 2):
            cfg = RolloutConfig(
                suite=args.suite,
                tasks=parse_task_range(args.tasks),
                episodes=args.episodes,
                workers=workers,
                backend=args.backend,
                save_episodes=False,
                run_dir=Path(tmp) / f"w{workers}",
            )
            summary = run_rollout(cfg, progress=False)
            rows[workers] = (summary["episodes"], summary["wall_s"], summary["steps_per_s_total"])
    print(f"\nepisodes per hour, {args.suite} tasks {args.tasks} x {args.episodes}, backend {args.backend}")
    print(f"{'workers':<9}{'episodes':>9}{'wall s':>9}{'episodes/h':>12}{'steps/s':>9}{'ratio':>7}")
    base = rows[1][0] / rows[1][1]
    for workers, (n, wall, steps) in rows.items():
        print(f"{workers:<9}{n:>9}{wall:>9.1f}{3600 * n / wall:>12.0f}{steps:>9.1f}{n / wall / base:>7.2f}")
    print("target: 2 workers / 1 worker >= 1.7 on 2 cores")
    return 0


if __name__ == "__main__":
    sys.exit(main())

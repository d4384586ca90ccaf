"""Reset time of a state-only LIBERO env: LIBERO's stock soft reset (`ControlEnv.reset` +
`set_init_state`) vs. the exact one the env uses (`sim_worker.soft_reset`), on the same env, in
alternating order, after a few random steps each time so every reset has something to clear.
Only the reset itself is timed (not the settle steps). Prints figures and the ratio; asserts nothing.

    python benchmarks/bench_reset.py --rounds 30
"""

from __future__ import annotations

import argparse
import logging
import statistics
import sys
import time

import numpy as np

from agentic_exec.suites import init_state_of
from sim_worker.env import LiberoEnv, LiberoEnvConfig
from sim_worker.soft_reset import soft_reset


def stock(env: LiberoEnv, index: int) -> None:
    env._env.reset()
    env._env.set_init_state(env._init_states[index])


def exact(env: LiberoEnv, index: int) -> None:
    soft_reset(env._env, env.task.task_id, index, env._init_states[index])


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--suite", default="libero_spatial")
    parser.add_argument("--task", type=int, default=0)
    parser.add_argument("--rounds", type=int, default=30, help="resets per arm")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.WARNING)
    env = LiberoEnv(LiberoEnvConfig(args.suite, args.task))
    rng = np.random.default_rng(0)
    times: dict[str, list[float]] = {"stock": [], "exact": []}
    arms = {"stock": stock, "exact": exact}
    try:
        env.reset(options={"init_state": 0})
        for r in range(args.rounds):
            order = ("stock", "exact") if r % 2 == 0 else ("exact", "stock")
            for name in order:
                for _ in range(5):
                    env.step(rng.uniform(-1, 1, 7))
                t0 = time.perf_counter()
                arms[name](env, init_state_of(r))
                times[name].append(time.perf_counter() - t0)
    finally:
        env.close()
    print(f"{args.suite} task {args.task}, {args.rounds} resets per arm (ms)")
    print("| arm | mean | median | p90 |")
    print("|---|---|---|---|")
    for name, values in times.items():
        ms = np.array(values) * 1e3
        print(f"| {name} | {ms.mean():.1f} | {np.median(ms):.1f} | {np.percentile(ms, 90):.1f} |")
    ratio = statistics.median(times["exact"]) / statistics.median(times["stock"])
    print(f"exact / stock (medians): {ratio:.3f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

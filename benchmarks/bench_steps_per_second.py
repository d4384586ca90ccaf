"""Control steps per second of LIBERO episodes with the policy called in process vs. through
the gRPC action server running in its own process (target: gRPC >= 0.90 of in process).

Both arms run the same episodes (same task, initial states and seeds) on one env, alternating
arm by arm so machine noise hits both alike. Prints figures and the ratio; asserts nothing.

    python benchmarks/bench_steps_per_second.py --episodes 6 --backend scripted
"""

from __future__ import annotations

import argparse
import logging
import os
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

from _server_process import launch  # noqa: E402

from services.action_server.backend import create_backend  # noqa: E402
from sim_worker.disturbance import DisturbanceConfig  # noqa: E402
from sim_worker.env import LiberoEnv, LiberoEnvConfig  # noqa: E402
from sim_worker.episode import EpisodeSpec, run_episode  # noqa: E402
from sim_worker.policy import LocalActionSource, RemoteActionSource  # noqa: E402


def run_arm(env, source, specs) -> tuple[int, float]:
    steps, busy = 0, 0.0
    for spec in specs:
        t0 = time.perf_counter()
        record = run_episode(env, source, spec, DisturbanceConfig())
        busy += time.perf_counter() - t0
        steps += record.steps
    return steps, busy


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--suite", default="libero_spatial")
    parser.add_argument("--task", type=int, default=0)
    parser.add_argument("--episodes", type=int, default=6, help="episodes per arm and round")
    parser.add_argument("--rounds", type=int, default=2, help="alternations of the two arms")
    parser.add_argument("--backend", default="scripted")
    args = parser.parse_args()
    logging.basicConfig(level=logging.WARNING)

    backend = create_backend(args.backend)
    meta = backend.metadata()
    env = LiberoEnv(
        LiberoEnvConfig(args.suite, args.task, cameras=dict(meta.cameras), privileged=meta.requires_privileged_state)
    )
    proc, target = launch(args.backend)
    try:
        local, remote = LocalActionSource(backend), RemoteActionSource(target)
        specs = [EpisodeSpec(args.suite, args.task, i, 1000 + i) for i in range(args.episodes)]
        run_arm(env, local, specs[:1])  # warm-up: numba JIT and first-call costs
        run_arm(env, remote, specs[:1])
        totals = {"in-process": [0, 0.0], "gRPC": [0, 0.0]}
        for _ in range(args.rounds):
            for name, source in (("in-process", local), ("gRPC", remote)):
                steps, busy = run_arm(env, source, specs)
                totals[name][0] += steps
                totals[name][1] += busy
        remote.close()
    finally:
        proc.terminate()
        proc.wait(timeout=10)
        env.close()
    rate = {name: steps / busy for name, (steps, busy) in totals.items()}
    print(
        f"\nsteps/s, {args.suite} task {args.task}, backend {args.backend}, "
        f"{args.rounds}x{args.episodes} episodes per arm"
    )
    print(f"{'arm':<12}{'steps':>8}{'seconds':>10}{'steps/s':>10}")
    for name, (steps, busy) in totals.items():
        print(f"{name:<12}{steps:>8}{busy:>10.2f}{rate[name]:>10.1f}")
    ratio = rate["gRPC"] / rate["in-process"]
    print(f"ratio gRPC / in-process: {ratio:.3f} (target >= 0.90)")
    return 0


if __name__ == "__main__":
    sys.exit(main())

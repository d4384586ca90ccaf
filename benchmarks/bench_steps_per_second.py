"""Control steps per second of LIBERO episodes with the policy called in process vs. through
the gRPC action server running in its own process (target: >= 0.90 of in process), and the full
loop with a gRPC supervisor (always-execute, so the episodes stay identical; target >= 0.85).

The gRPC arms: "gRPC" is RemoteBackend as workers use it (one reused InferStream), "gRPC unary"
one unary Infer per step (how it called before). `infer p50` is the median per-episode p50 of
the policy call as the episode loop times it (ActionQueue).

Both arms run the same episodes (same task, initial states and seeds) on one env, alternating
arm by arm so machine noise hits both alike. Prints figures and the ratio; asserts nothing.

    python benchmarks/bench_steps_per_second.py --episodes 6 --backend scripted
"""

from __future__ import annotations

import argparse
import logging
import statistics
import sys
import time
from dataclasses import dataclass, field

from agentic_exec.processes import server_process
from services.action_server.backend import create_backend
from services.action_server.client import RemoteBackend
from sim_worker.disturbance import DisturbanceConfig
from sim_worker.env import LiberoEnv, LiberoEnvConfig
from sim_worker.episode import EpisodeSpec, run_episode
from sim_worker.supervision import SupervisorLink


@dataclass
class Tally:
    """One arm's totals: steps, seconds of episodes, and where the seconds went."""

    steps: int = 0
    seconds: float = 0.0
    env_s: float = 0.0
    infer_s: float = 0.0
    calls: int = 0
    infer_p50: list[float] = field(default_factory=list)

    def add(self, record, seconds: float) -> None:
        t = record.timings
        self.steps += record.steps
        self.seconds += seconds
        self.env_s += t["env_step_ms"] * record.steps / 1e3
        self.infer_s += t["infer_ms_mean"] * t["infer_calls"] / 1e3
        self.calls += int(t["infer_calls"])
        self.infer_p50.append(t["infer_ms_p50"])

    @property
    def rate(self) -> float:
        return self.steps / self.seconds


def run_arm(env, source, specs, tally: Tally, supervisor=None) -> None:
    for spec in specs:
        t0 = time.perf_counter()
        record = run_episode(env, source, spec, DisturbanceConfig(), supervisor=supervisor)
        tally.add(record, time.perf_counter() - t0)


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
    with (
        server_process("serve", "--backend", args.backend, "--port", "0") as target,
        server_process("supervise", "--policy", "always-execute", "--port", "0", "--no-rest") as supervised,
    ):
        local, remote, unary = backend, RemoteBackend(target), RemoteBackend(target, stream=False)
        link = SupervisorLink(supervised)
        arms = {
            "in-process": (local, None),
            "gRPC": (remote, None),
            "gRPC unary": (unary, None),
            "gRPC+supervisor": (remote, link),
        }
        specs = [EpisodeSpec(args.suite, args.task, i, 1000 + i) for i in range(args.episodes)]
        for source, supervisor in arms.values():  # warm-up: numba JIT and first-call costs
            run_arm(env, source, specs[:1], Tally(), supervisor)
        tallies = {name: Tally() for name in arms}
        for _ in range(args.rounds):
            for name, (source, supervisor) in arms.items():
                run_arm(env, source, specs, tallies[name], supervisor)
        remote.close()
        unary.close()
        link.close()
    env.close()
    base = tallies["in-process"]
    print(
        f"\nsteps/s, {args.suite} task {args.task}, backend {args.backend}, "
        f"{args.rounds}x{args.episodes} episodes per arm"
    )
    print(
        f"{'arm':<18}{'steps':>7}{'seconds':>9}{'steps/s':>9}{'ratio':>7}"
        f"{'env ms/step':>13}{'infer ms/call':>15}{'p50':>7}{'rest ms/step':>14}"
    )
    for name, t in tallies.items():
        rest = (t.seconds - t.env_s - t.infer_s) / t.steps * 1e3
        print(
            f"{name:<18}{t.steps:>7}{t.seconds:>9.2f}{t.rate:>9.1f}{t.rate / base.rate:>7.3f}"
            f"{t.env_s / t.steps * 1e3:>13.3f}{t.infer_s / t.calls * 1e3:>15.3f}"
            f"{statistics.median(t.infer_p50):>7.3f}{rest:>14.3f}"
        )
    print("targets: gRPC / in-process >= 0.90; gRPC+supervisor / in-process >= 0.85")
    return 0


if __name__ == "__main__":
    sys.exit(main())

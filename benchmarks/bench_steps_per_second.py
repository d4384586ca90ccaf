"""Control steps per second of LIBERO episodes with the policy called in process vs. through
the gRPC action server running in its own process (target: >= 0.90 of in process), and the full
loop with a gRPC supervisor (always-execute, so the episodes stay identical; target >= 0.85).

The gRPC arms: "gRPC" is RemoteBackend as workers use it (one reused InferStream), "gRPC unary"
one unary Infer per step (how it called before). "in-process + bare gRPC" is the floor under any
remote policy here: the policy runs in process, and each call also encodes its request as
RemoteBackend does and makes the round trip to a server that does nothing but answer 128 bytes
(bench_grpc_floor.py); what a real action server costs beyond that floor is its own overhead.
"in-process + socket" makes the same exchange over a plain socket pair instead, without gRPC:
the part of the floor that is the two processes and the kernel.

Every episode (task, initial state, seed) is run by every arm back to back, in an order that
rotates from episode to episode, so the machine's drift hits all arms alike; the ratio's 95%
interval is a bootstrap over those episodes. Where the time goes, per arm: the env's step
(physics, observation), the policy call as the episode loop times it (ActionQueue; mean per call
and the median of the per-episode p50) and the rest of the loop. Prints figures; asserts nothing.

    python benchmarks/bench_steps_per_second.py --episodes 6 --rounds 2 --backend scripted
"""

from __future__ import annotations

import argparse
import logging
import statistics
import sys
import tempfile
import time
from dataclasses import dataclass, field

import bench_grpc_floor
import numpy as np
from tqdm import tqdm

from agentic_exec.contract import ALWAYS_EXECUTE
from agentic_exec.policy import PolicyBackend
from agentic_exec.processes import server_process
from services.action_server.backend import create_backend
from services.action_server.client import RemoteBackend, infer_request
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


class BareRoundTrip(PolicyBackend):
    """`backend` in process, plus, per call, the round trip of its encoded request to a peer
    that only answers (`call(bytes) -> bytes`: bench_grpc_floor.blocking_client, or .socket_peer)."""

    def __init__(self, backend: PolicyBackend, call) -> None:
        self.backend, self.call = backend, call

    def metadata(self):
        return self.backend.metadata()

    def reset(self, episode_id: str, task_id: str, seed: int = 0) -> None:
        self.backend.reset(episode_id, task_id, seed)

    def infer(self, obs):
        self.call(infer_request(1, obs).SerializeToString())
        return self.backend.infer(obs)


def run_one(env, source, spec, tally: Tally, supervisor=None) -> tuple[int, float]:
    t0 = time.perf_counter()
    record = run_episode(env, source, spec, DisturbanceConfig(), supervisor=supervisor)
    seconds = time.perf_counter() - t0
    tally.add(record, seconds)
    return record.steps, seconds


def ratio_interval(units: list[dict[str, tuple[int, float]]], arm: str, base: str, draws: int = 2000) -> tuple:
    """95% bootstrap interval of rate(arm) / rate(base) over the paired episodes `units`."""
    rng = np.random.default_rng(0)
    ratios = []
    for _ in range(draws):
        picked = [units[i] for i in rng.integers(0, len(units), len(units))]
        rate = {name: sum(u[name][0] for u in picked) / sum(u[name][1] for u in picked) for name in (arm, base)}
        ratios.append(rate[arm] / rate[base])
    return tuple(np.percentile(ratios, [2.5, 97.5]))


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--suite", default="libero_spatial")
    parser.add_argument("--task", type=int, default=0)
    parser.add_argument("--episodes", type=int, default=6, help="initial states (episodes per arm and round)")
    parser.add_argument("--rounds", type=int, default=2, help="times each episode is run by every arm")
    parser.add_argument("--backend", default="scripted")
    args = parser.parse_args()
    logging.basicConfig(level=logging.WARNING)

    backend = create_backend(args.backend)
    meta = backend.metadata()
    env = LiberoEnv(LiberoEnvConfig.for_policy(meta, args.suite, args.task))
    with (
        tempfile.TemporaryDirectory() as tmp,
        server_process("serve", "--backend", args.backend, "--port", "0") as target,
        server_process("supervise", "--policy", ALWAYS_EXECUTE, "--port", "0", "--no-rest") as supervised,
    ):
        bare, bare_target = bench_grpc_floor.start("thread-pool", f"{tmp}/bare.port")
        peer, peer_call = bench_grpc_floor.socket_peer()
        local, remote, unary = backend, RemoteBackend(target), RemoteBackend(target, stream=False)
        link = SupervisorLink(supervised)
        arms = {
            "in-process": (local, None),
            "in-process + socket": (BareRoundTrip(local, peer_call), None),
            "in-process + bare gRPC": (BareRoundTrip(local, bench_grpc_floor.blocking_client(bare_target)), None),
            "gRPC": (remote, None),
            "gRPC unary": (unary, None),
            "gRPC+supervisor": (remote, link),
        }
        specs = [EpisodeSpec(args.suite, args.task, i, 1000 + i) for i in range(args.episodes)]
        for source, supervisor in arms.values():  # warm-up: numba JIT and first-call costs
            run_one(env, source, specs[0], Tally(), supervisor)
        tallies = {name: Tally() for name in arms}
        names = list(arms)
        units: list[dict[str, tuple[int, float]]] = []
        for k, spec in enumerate(tqdm([s for _ in range(args.rounds) for s in specs], desc="episodes", unit="ep")):
            unit = {}
            for name in names[k % len(names) :] + names[: k % len(names)]:
                source, supervisor = arms[name]
                unit[name] = run_one(env, source, spec, tallies[name], supervisor)
            units.append(unit)
        remote.close()
        unary.close()
        link.close()
        bare.kill()
        peer.kill()
    env.close()
    base = tallies["in-process"]
    print(
        f"\nsteps/s, {args.suite} task {args.task}, backend {args.backend}, "
        f"{args.rounds}x{args.episodes} episodes per arm, paired"
    )
    print(
        f"{'arm':<24}{'steps':>7}{'seconds':>9}{'steps/s':>9}{'ratio':>7}{'95% CI':>16}"
        f"{'env ms/step':>13}{'infer ms/call':>15}{'p50':>7}{'rest ms/step':>14}"
    )
    for name, t in tallies.items():
        rest = (t.seconds - t.env_s - t.infer_s) / t.steps * 1e3
        low, high = ratio_interval(units, name, "in-process")
        print(
            f"{name:<24}{t.steps:>7}{t.seconds:>9.2f}{t.rate:>9.1f}{t.rate / base.rate:>7.3f}"
            f"{f'[{low:.3f}, {high:.3f}]':>16}"
            f"{t.env_s / t.steps * 1e3:>13.3f}{t.infer_s / t.calls * 1e3:>15.3f}"
            f"{statistics.median(t.infer_p50):>7.3f}{rest:>14.3f}"
        )
    print("targets: gRPC / in-process >= 0.90; gRPC+supervisor / in-process >= 0.85")
    return 0


if __name__ == "__main__":
    sys.exit(main())

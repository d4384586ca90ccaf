"""Decision latency of the supervisor over loopback: the time from sending the K-th step record of
a decision interval to receiving its Directive, with 1 and 8 concurrent worker streams.

The supervisor runs in its own process (`agentic-exec supervise --port 0`), as deployed; each
worker stream runs in its own client process, as simulation workers do, so client threads do not
share a GIL. A worker sends a record every `--step-ms` (default 12 ms, LIBERO's state-only
env.step, see bench_steps_per_second.py) without waiting, except after the K-th of each interval, where it waits for
the Directive; workers start at random phases of the interval, as independent simulations do.
The in-process row times `SupervisionSession.step` on the decision steps (the method's own cost);
the floor row a unary GetConfig after the same idle gap (what any rpc costs on this machine).
The synthetic arm moves, then stalls, then moves, so
quality (and the threshold rule) change. Prints a table; asserts nothing.

    .venv/bin/python benchmarks/bench_supervisor.py [--policy always-execute|threshold|learned]
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import os
import queue
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

from agentic_exec.contract import ALWAYS_EXECUTE, THRESHOLD
from agentic_exec.contract import DECISION_INTERVAL as K
from agentic_exec.processes import server_process

ROOT = Path(__file__).resolve().parents[1]
_DONE = object()


def supervisor_process(policy: str):
    """`agentic-exec supervise` in a child process; yields its address."""
    return server_process("supervise", "--policy", policy, "--port", "0", "--no-rest", "--decision-interval", str(K))


def _messages(worker: int, step: int, phase_len: int = 60):
    """The StepRecord message of `step` for a synthetic arm: moves, stalls, moves (phases of 60)."""
    from agentic_exec.tensor import encode_tensor
    from agentic_exec.v1 import supervisor_pb2 as pb

    moving = (step // phase_len) % 2 == 0
    proprio = np.zeros(16, np.float32)
    proprio[:3] = [0.002 * step if moving else 0.002 * phase_len, 0.001 * worker, 1.0]
    proprio[3], proprio[7], proprio[8] = 1.0, 0.04, -0.04
    action = np.array([0.5, 0, 0, 0, 0, 0, -1], np.float32)
    record = pb.StepRecord(step=step, proprio=encode_tensor(proprio), action=encode_tensor(action))
    return pb.WorkerMessage(step=record)


def run_worker(address: str, worker: int, decisions: int, warmup: int, step_ms: float, start_at: float) -> list[float]:
    """One worker process, one long episode: a record every `step_ms`, starting at a random phase
    of the decision interval; returns the latencies (ms) of the decisions after `warmup`."""
    import grpc

    from agentic_exec.v1 import supervisor_pb2 as pb
    from agentic_exec.v1 import supervisor_pb2_grpc

    requests: queue.Queue = queue.Queue()
    replies: queue.Queue = queue.Queue()

    def read(call) -> None:
        try:
            for directive in call:
                replies.put(directive)
        finally:
            replies.put(_DONE)

    with grpc.insecure_channel(address) as channel:
        grpc.channel_ready_future(channel).result(timeout=30)
        call = supervisor_pb2_grpc.SupervisorStub(channel).Supervise(iter(requests.get, _DONE))
        reader = threading.Thread(target=read, args=(call,), daemon=True)
        reader.start()
        total = decisions + warmup
        messages = [_messages(worker, s) for s in range(total * K)]  # built up front: off the timed path
        start = pb.EpisodeStart(episode_id=f"bench-{worker}-{time.time_ns()}", task_id="libero_10/0")
        requests.put(pb.WorkerMessage(start=start))
        phase = np.random.default_rng(worker).uniform(0, K * step_ms) / 1000.0
        time.sleep(max(start_at - time.time(), 0.0) + phase)  # together, but not in lock step
        latencies = []
        for s, message in enumerate(messages):
            time.sleep(step_ms / 1000.0)  # the worker's env.step
            t0 = time.perf_counter()
            requests.put(message)
            if (s + 1) % K:
                continue  # no reply to a non-decision step
            directive = replies.get(timeout=30)
            elapsed = (time.perf_counter() - t0) * 1000.0
            assert directive is not _DONE and directive.nominal_step == s + 1, "directive out of step"
            if s // K >= warmup:
                latencies.append(elapsed)
        requests.put(pb.WorkerMessage(end=pb.EpisodeEnd(success=True, reason="success")))
        requests.put(_DONE)
        reader.join(10.0)  # let the stream end before the channel closes
    return latencies


def measure(address: str, streams: int, decisions: int, warmup: int, step_ms: float) -> list[float]:
    ctx = mp.get_context("spawn")  # no gRPC state is inherited by the workers
    start_at = time.time() + 3.0 + 0.5 * streams  # time for the spawned interpreters to import
    with ctx.Pool(streams) as pool:
        args = [(address, i, decisions, warmup, step_ms, start_at) for i in range(streams)]
        return [x for part in pool.starmap(run_worker, args) for x in part]


def in_process(policy: str, decisions: int, warmup: int) -> list[float]:
    """The same decisions through SupervisionSession.step in this process: the method's own cost."""
    import torch

    from agentic_exec.method.by_name import make_policy
    from agentic_exec.method.policies import PolicyHolder
    from agentic_exec.method.session import EpisodeInfo, SessionConfig, SupervisionSession
    from services.supervisor.servicer import step_from_proto

    torch.set_num_threads(1)
    session = SupervisionSession(
        EpisodeInfo("in-process", "libero_10/0"), SessionConfig(), PolicyHolder(make_policy(policy))
    )
    records = [step_from_proto(_messages(0, s).step) for s in range((decisions + warmup) * K)]
    latencies = []
    for s, record in enumerate(records):
        t0 = time.perf_counter()
        decision = session.step(record)
        if decision is not None and s // K >= warmup:
            latencies.append((time.perf_counter() - t0) * 1000.0)
    return latencies


def unary_floor(address: str, n: int, step_ms: float) -> list[float]:
    """GetConfig round trips after the same idle gap: what any rpc costs on this machine."""
    import grpc

    from agentic_exec.v1 import supervisor_pb2 as pb
    from agentic_exec.v1 import supervisor_pb2_grpc

    with grpc.insecure_channel(address) as channel:
        stub = supervisor_pb2_grpc.SupervisorStub(channel)
        stub.GetConfig(pb.GetConfigRequest(), timeout=30)
        samples = []
        for _ in range(n):
            time.sleep(step_ms / 1000.0)
            t0 = time.perf_counter()
            stub.GetConfig(pb.GetConfigRequest(), timeout=10)
            samples.append((time.perf_counter() - t0) * 1000.0)
    return samples


def learned_checkpoint(directory: Path) -> str:
    """A random 2 x 256 tanh actor-critic (the default size), written as a real checkpoint."""
    from agentic_exec.method.policies import LearnedPolicy

    return str(LearnedPolicy.random(seed=0, policy_version=1).save_checkpoint(directory / "bench.safetensors"))


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--policy", default="learned", choices=[ALWAYS_EXECUTE, THRESHOLD, "learned"])
    parser.add_argument("--streams", default="1,8", help="comma-separated numbers of concurrent worker streams")
    parser.add_argument("--decisions", type=int, default=300, help="timed decisions per stream")
    parser.add_argument("--warmup", type=int, default=30, help="untimed decisions per stream first")
    parser.add_argument("--step-ms", type=float, default=12.0, help="time between a worker's records (env.step)")
    args = parser.parse_args()
    counts = [int(x) for x in args.streams.split(",")]
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        policy = learned_checkpoint(Path(tmp)) if args.policy == "learned" else args.policy
        rows.append(("in process (no gRPC)", in_process(policy, args.decisions, args.warmup)))
        with supervisor_process(policy) as address:
            rows.append(("gRPC GetConfig (floor)", unary_floor(address, args.decisions, args.step_ms)))
            for streams in counts:
                samples = measure(address, streams, args.decisions, args.warmup, args.step_ms)
                rows.append((f"{streams} stream{'s' if streams > 1 else ''}", samples))
    print(
        f"Supervisor decision latency over loopback: policy {args.policy}, K={K}, server and each worker in "
        f"their own process, {os.cpu_count()} CPUs"
    )
    header = f"{'case':<22}{'decisions':>10}{'p50 ms':>9}{'p90 ms':>9}{'p99 ms':>9}{'max ms':>9}"
    print(header)
    print("-" * len(header))
    for case, samples in rows:
        p50, p90, p99 = np.percentile(samples, [50, 90, 99])
        print(f"{case:<22}{len(samples):>10}{p50:>9.3f}{p90:>9.3f}{p99:>9.3f}{max(samples):>9.3f}")
    print("(from sending the K-th step record to receiving its Directive; target p99 <= 2 ms)")
    return 0


if __name__ == "__main__":
    sys.exit(main())

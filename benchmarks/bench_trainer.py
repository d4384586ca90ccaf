"""Trainer figures, each as a ratio against a baseline measured in the same run:

1. PPO update time per 1,000 decisions (the default network, 2 x 256 tanh, and PPO settings),
   against a single forward + backward pass over the same batch (the floor of any update).
2. Decisions per second the trainer ingests over gRPC (SubmitEpisode of 40-decision episodes
   from one client, no update running), against unary GetStatus round trips per second.
3. Supervisor decision latency p50/p99 while the trainer publishes a new policy version every
   `--publish-every` seconds (the supervisor downloads and swaps each one), against the same
   supervisor attached to the trainer without publishing. Supervisor and workers run in their
   own processes (as bench_supervisor.py); the trainer runs in this one.

    .venv/bin/python benchmarks/bench_trainer.py [--decisions 200] [--streams 4]
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

from bench_supervisor import measure  # noqa: E402 - the worker-stream driver of the latency benchmark

from agentic_exec.processes import server_process  # noqa: E402

P = 60  # a LIBERO-sized critic input (object poses and joints of a spatial task)


def _episodes(n: int, length: int, generation: int = 1, version: int = 0, worker: str = "bench"):
    from agentic_exec.tensor import encode_tensor
    from agentic_exec.v1 import trainer_pb2

    rng = np.random.default_rng(0)
    out = []
    for i in range(n):
        m = trainer_pb2.TrainingEpisode(
            worker_id=worker,
            sequence=i,
            episode_id=f"e{i}",
            task_id="t/0",
            reason="budget",
            steps=5 * length,
        )
        m.final_observation.CopyFrom(encode_tensor(rng.standard_normal(500).astype(np.float32)))
        m.final_privileged.CopyFrom(encode_tensor(rng.standard_normal(P).astype(np.float32)))
        for _ in range(length):
            m.decisions.add(
                actor_observation=encode_tensor(rng.standard_normal(500).astype(np.float32)),
                privileged=encode_tensor(rng.standard_normal(P).astype(np.float32)),
                mode=int(rng.integers(0, 3)),
                log_prob=-1.386,
                policy_version=version,
                generation=generation,
            )
        out.append(m)
    return out


def update_time(tmp: Path, decisions: int) -> tuple[float, float]:
    """(seconds per PPO update, seconds per forward+backward) on `decisions` decisions."""
    import torch

    from trainer.intake import decode_episode
    from trainer.learner import Learner
    from trainer.settings import TrainerSettings

    torch.set_num_threads(1)
    settings = TrainerSettings(checkpoint_dir=tmp / "upd", privileged_dim=P, ppo={"batch_decisions": decisions})
    learner = Learner(settings)
    episodes = [decode_episode(m, 500, P, learner.rewards, settings.timeout) for m in _episodes(decisions // 40, 40)]
    learner.update(episodes, [0])  # warm-up
    t0 = time.perf_counter()
    learner.update(episodes, [0])
    update_s = time.perf_counter() - t0
    obs = torch.from_numpy(np.concatenate([e.obs for e in episodes]))
    priv = torch.from_numpy(np.concatenate([e.privileged for e in episodes]))
    modes = torch.from_numpy(np.concatenate([e.modes for e in episodes]))
    t0 = time.perf_counter()
    log_prob, entropy, value = learner.network.evaluate(obs, modes, priv)
    (log_prob.mean() + entropy.mean() + value.mean()).backward()
    return update_s, time.perf_counter() - t0


def ingest_rate(tmp: Path, episodes: int) -> tuple[float, float]:
    """(decisions/s accepted by SubmitEpisode, GetStatus calls/s)."""
    from trainer.client import TrainerClient
    from trainer.server import start_trainer
    from trainer.settings import TrainerSettings

    running = start_trainer(
        TrainerSettings(port=0, checkpoint_dir=tmp / "ingest", privileged_dim=P, ppo={"batch_decisions": 10**9})
    )
    messages = _episodes(episodes, 40)
    try:
        with TrainerClient(running.address) as client:
            client.status()
            t0 = time.perf_counter()
            for m in messages:
                assert client.submit(m).accepted
            ingest = episodes * 40 / (time.perf_counter() - t0)
            t0 = time.perf_counter()
            for _ in range(episodes):
                client.status()
            unary = episodes / (time.perf_counter() - t0)
    finally:
        running.stop(0)
    return ingest, unary


def latency(tmp: Path, publish_every: float | None, streams: int, decisions: int, warmup: int) -> list[float]:
    from trainer.server import start_trainer
    from trainer.settings import TrainerSettings

    running = start_trainer(TrainerSettings(port=0, checkpoint_dir=tmp / f"lat{publish_every}", privileged_dim=P))
    stop = threading.Event()

    def publisher() -> None:  # a new version every few seconds, as a trainer mid-training does
        while not stop.wait(publish_every):
            running.core.learner.state.version += 1
            running.core.publish()

    thread = threading.Thread(target=publisher, daemon=True)
    try:
        args = ("supervise", "--port", "0", "--no-rest", "--trainer", running.address)
        with server_process(*args) as address:
            if publish_every:
                thread.start()
            return measure(address, streams, decisions, warmup, 12.0)
    finally:
        stop.set()
        running.stop(0)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--batch", type=int, default=1000, help="decisions per timed PPO update")
    parser.add_argument("--episodes", type=int, default=200, help="40-decision episodes submitted for the ingest rate")
    parser.add_argument("--streams", type=int, default=4, help="concurrent worker streams in the latency arms")
    parser.add_argument("--decisions", type=int, default=200, help="timed decisions per stream")
    parser.add_argument("--warmup", type=int, default=20)
    parser.add_argument("--publish-every", type=float, default=2.0, help="seconds between published versions")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        update_s, floor_s = update_time(tmp, args.batch)
        ingest, unary = ingest_rate(tmp, args.episodes)
        quiet = latency(tmp, None, args.streams, args.decisions, args.warmup)
        busy = latency(tmp, args.publish_every, args.streams, args.decisions, args.warmup)
    print(f"Trainer benchmarks ({os.cpu_count()} CPUs, torch threads 1)")
    print(
        f"PPO update, {args.batch} decisions: {update_s * 1000 / args.batch * 1000:.0f} ms per 1,000 decisions "
        f"({update_s / floor_s:.1f} x one forward+backward pass of the batch)"
    )
    print(f"ingest over gRPC: {ingest:,.0f} decisions/s ({ingest / 40 / unary:.2f} x the GetStatus call rate)")
    print(f"{'supervisor decision latency':<34}{'decisions':>10}{'p50 ms':>9}{'p99 ms':>9}")
    for name, samples in (
        ("trainer attached, no publishing", quiet),
        (f"publishing every {args.publish_every:g} s", busy),
    ):
        p50, p99 = np.percentile(samples, [50, 99])
        print(f"{name:<34}{len(samples):>10}{p50:>9.3f}{p99:>9.3f}")
    q50, q99 = np.percentile(quiet, [50, 99])
    b50, b99 = np.percentile(busy, [50, 99])
    print(f"ratio publishing / quiet: p50 {b50 / q50:.2f}, p99 {b99 / q99:.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""Batched inference on one Diffusion Policy action server: throughput and latency with 1, 2
and 4 workers, batching on vs off, and the model's batch-size curve.

The benchmark writes a Diffusion Policy checkpoint with random weights (the timing does not
depend on what the weights learned) on proprioception only, serves it with
`agentic-exec serve --backend diffusion` in a separate process three ways: off, library kernels
(the backend's default: torch's kernels on torch's threads, calls concurrent, no batching), off,
batch-invariant (`--option batch_invariant=true --max-batch 1`) and on (`batch_invariant=true
--max-batch B --batch-wait-ms W`), and drives each with N workers:
threads that each run episodes as a simulation worker does (Reset, then one InferStream call
per chunk, the chunk's control steps simulated by sleeping `--step-ms` per step, which takes no
CPU: it stands for simulators on other cores or hosts). It prints policy calls/s, episodes per
hour (calls/s over the calls of a `--max-steps` episode), and the p50/p99 of the policy call as
the worker sees it, with the on/off ratios; then the latency of one `sample` at batch sizes
1-16 in this process, in the batch-invariant mode the backend serves with and with the
library's kernels, so a GPU user can read off what batching buys there. Prints figures only;
asserts nothing.

    .venv/bin/python benchmarks/bench_batching.py  # 9 servers, then the curve: 169 s on the idle 2-core VM
    .venv/bin/python benchmarks/bench_batching.py --channels 64,128,256 --seconds 20 --workers 1,2,4,8
"""

from __future__ import annotations

import argparse
import math
import re
import statistics
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

from agentic_exec.demos import PROPRIO_KEYS, demo_observation, observation_vector
from agentic_exec.observation import STATE_DIM, Observation
from agentic_exec.processes import server_process
from services.action_server.client import RemoteBackend

TASK = "libero_spatial/0"


def _observation(episode: str, step: int, rng: np.random.Generator) -> Observation:
    state = rng.standard_normal(STATE_DIM).astype(np.float32)
    state[3:7] = [0.9999, 0.01, 0.0, 0.01]  # a unit quaternion, as the env sends
    return Observation(state=state, task_id=TASK, episode_id=episode, step=step, instruction="bench")


def write_checkpoint(directory: Path, channels: tuple[int, ...], inference_steps: int):
    """A randomly initialised policy on proprioception, saved as `train-policy` saves one."""
    import torch

    from services.backends.diffusion.policy import DiffusionPolicy, MinMaxNormalizer, save_policy
    from services.backends.diffusion.settings import DiffusionConfig

    keys = list(PROPRIO_KEYS)
    dim = observation_vector(demo_observation(_observation("x", 0, np.random.default_rng(0))), keys).size
    config = DiffusionConfig(obs_keys=keys, obs_dim=dim, channels=channels, inference_steps=inference_steps)
    torch.manual_seed(0)
    policy = DiffusionPolicy(
        config, MinMaxNormalizer(-np.ones(dim), np.ones(dim)), MinMaxNormalizer(-np.ones(7), np.ones(7))
    )
    save_policy(policy, directory, {"task_id": TASK})
    return policy


def _worker(address: str, index: int, args, stop, measuring, warm, out: dict) -> None:
    """Episodes until `stop`: Reset, then a call per chunk, sleeping the chunk's simulated steps.
    Releases `warm` (a barrier) after its first call: the server's first call loads the sampler."""
    rng = np.random.default_rng(index)
    backend = RemoteBackend(address, timeout_s=120.0)
    chunk = backend.metadata().chunk_size
    backend.reset("warm", TASK)
    backend.infer(_observation("warm", 0, rng))
    warm.wait()
    latencies, episodes = [], 0
    try:
        while not stop.is_set():
            episode = f"w{index}/e{episodes}"
            backend.reset(episode, TASK, seed=1000 * index + episodes)
            for step in range(0, args.max_steps, chunk):
                if stop.is_set():
                    break
                obs = _observation(episode, step, rng)
                start = time.perf_counter()
                backend.infer(obs)
                if measuring.is_set():
                    latencies.append((time.perf_counter() - start) * 1000.0)
                time.sleep(args.step_ms * chunk / 1000.0)
            episodes += 1
    finally:
        backend.close()
        out[index] = latencies


#: Server configurations compared: name -> extra `serve` arguments (the batching ones from args).
MODES = {
    "off, batch-invariant": ["--max-batch", "1", "--option", "batch_invariant=true"],
    "off, library kernels": ["--max-batch", "1"],
    "on": None,
}


def measure(checkpoint: Path, workers: int, mode: str, args) -> dict:
    """One server, `workers` concurrent workers for warmup + seconds; figures of the measured part."""
    batching = ["--max-batch", str(args.max_batch), "--batch-wait-ms", f"{args.wait_ms:g}"]
    extra = MODES[mode] or [*batching, "--option", "batch_invariant=true"]
    threads = ["--option", f"threads={args.threads}"] if args.threads else []
    serve = ["serve", "--backend", "diffusion", "--port", "0", "--option", f"checkpoint={checkpoint}", *threads]
    log_file = Path(tempfile.mkdtemp()) / "server.log"
    with server_process(*serve, *extra, log_file=log_file) as address:
        stop, measuring, warm, out = threading.Event(), threading.Event(), threading.Barrier(workers + 1), {}
        pool = [
            threading.Thread(target=_worker, args=(address, i, args, stop, measuring, warm, out), daemon=True)
            for i in range(workers)
        ]
        for thread in pool:
            thread.start()
        warm.wait()
        time.sleep(args.warmup)
        measuring.set()
        time.sleep(args.seconds)
        measuring.clear()
        stop.set()
        for thread in pool:
            thread.join()
    latencies = sorted(x for w in out.values() for x in w)
    calls_per_s = len(latencies) / args.seconds
    chunk = 8  # DiffusionConfig's action_horizon, the served chunk
    return {
        "calls_per_s": calls_per_s,
        "episodes_per_h": calls_per_s * 3600.0 / math.ceil(args.max_steps / chunk),
        "p50": statistics.median(latencies) if latencies else float("nan"),
        "p99": latencies[min(len(latencies) - 1, int(0.99 * len(latencies)))] if latencies else float("nan"),
        "calls": len(latencies),
        "mean_batch": _mean_batch(log_file),
    }


def _mean_batch(log_file: Path) -> str:
    """The mean batch size the server logged when it stopped ("-" without batching)."""
    for _ in range(50):  # the log's last lines arrive just after the process exits
        if match := re.search(r"batches \(mean ([0-9.]+)\)", log_file.read_text()):
            return match.group(1)
        if "batching=off" in log_file.read_text() and "stopped" in log_file.read_text():
            return "-"
        time.sleep(0.1)
    return "?"


def batch_curve(policy, sizes: list[int], repeats: int) -> list[tuple[int, float, float]]:
    """(B, ms per sample call invariant, ms with the library's kernels), median of `repeats`."""
    import torch

    c = policy.config
    rows, before = [], torch.get_num_threads()
    for size in sizes:
        obs = np.random.default_rng(size).uniform(-1, 1, (size, c.obs_horizon, c.obs_dim)).astype(np.float32)
        times = {}
        for invariant in (True, False):
            policy.network.set_batch_invariant(invariant)
            generators = [torch.Generator().manual_seed(i) for i in range(size)]
            threads = 1 if invariant else before  # as the backend runs it
            torch.set_num_threads(threads)
            policy.sample(obs, generator=generators)  # warm
            samples = []
            for _ in range(repeats):
                start = time.perf_counter()
                policy.sample(obs, generator=generators)
                samples.append((time.perf_counter() - start) * 1000.0)
            torch.set_num_threads(before)
            times[invariant] = statistics.median(samples)
        rows.append((size, times[True], times[False]))
    policy.network.set_batch_invariant(True)
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--workers", default="1,2,4", help="worker counts, comma-separated")
    parser.add_argument("--channels", default="32,64,128", help="U-Net channels (the default model: 32,64,128)")
    parser.add_argument("--inference-steps", type=int, default=10, help="DDIM steps per call")
    parser.add_argument("--max-batch", type=int, default=8)
    parser.add_argument("--wait-ms", type=float, default=2.0, help="--batch-wait-ms of the batching server")
    parser.add_argument("--step-ms", type=float, default=13.0, help="simulated control step (LIBERO on this VM: ~13)")
    parser.add_argument("--max-steps", type=int, default=220, help="control steps of an episode (libero_spatial)")
    parser.add_argument("--seconds", type=float, default=8.0, help="measured seconds per configuration")
    parser.add_argument("--warmup", type=float, default=2.0, help="unmeasured seconds first")
    parser.add_argument("--threads", type=int, default=0, help="torch threads of the server (0: torch's default)")
    parser.add_argument("--sizes", default="1,2,4,8,16", help="batch sizes of the model's curve")
    parser.add_argument("--repeats", type=int, default=10)
    args = parser.parse_args()
    import os

    import torch

    channels = tuple(int(c) for c in args.channels.split(","))
    print(
        f"Diffusion Policy U-Net channels {channels}, {args.inference_steps} DDIM steps, chunk 8; "
        f"{os.cpu_count()} CPUs, torch {torch.__version__}, {torch.get_num_threads()} threads"
    )
    print(
        f"workers: episodes of {args.max_steps} steps, {args.step_ms:g} ms simulated per step (sleep); "
        f"batching on = --max-batch {args.max_batch} --batch-wait-ms {args.wait_ms:g}; "
        f"{args.seconds:g} s measured per row after {args.warmup:g} s"
    )
    with tempfile.TemporaryDirectory() as tmp:
        checkpoint = Path(tmp) / "policy"
        policy = write_checkpoint(checkpoint, channels, args.inference_steps)
        print()
        print("| workers | batching | policy calls/s | episodes/h | call p50 ms | call p99 ms | mean batch |")
        print("|---|---|---|---|---|---|---|")
        ratios = []
        for workers in (int(w) for w in args.workers.split(",")):
            rows = {mode: measure(checkpoint, workers, mode, args) for mode in MODES}
            for mode, r in rows.items():
                print(
                    f"| {workers} | {mode} | {r['calls_per_s']:.1f} | {r['episodes_per_h']:.0f} | "
                    f"{r['p50']:.1f} | {r['p99']:.1f} | {r['mean_batch']} |",
                    flush=True,
                )
            on, off, library = rows["on"], rows["off, batch-invariant"], rows["off, library kernels"]
            ratios.append(
                (
                    workers,
                    on["calls_per_s"] / off["calls_per_s"],
                    on["p50"] / off["p50"],
                    on["calls_per_s"] / library["calls_per_s"],
                    on["p50"] / library["p50"],
                )
            )
        print()
        print("| workers | throughput on/off | p50 on/off | throughput on/off library | p50 on/off library |")
        print("|---|---|---|---|---|")
        for workers, *r in ratios:
            print(f"| {workers} | {r[0]:.2f}x | {r[1]:.2f}x | {r[2]:.2f}x | {r[3]:.2f}x |")
        print()
        print("Batch-size curve of one sample() call in this process (median of", args.repeats, "calls):")
        print("| B | ms, batch-invariant, 1 thread (served) | ms per episode | ms, library kernels | ms per episode |")
        print("|---|---|---|---|---|")
        for size, invariant, library in batch_curve(policy, [int(s) for s in args.sizes.split(",")], args.repeats):
            print(f"| {size} | {invariant:.1f} | {invariant / size:.1f} | {library:.1f} | {library / size:.1f} |")


if __name__ == "__main__":
    main()

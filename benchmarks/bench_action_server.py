"""Round-trip latency of the ActionServer over loopback against calling the backend in process.

Uses the constant test backend, so the figures are pure transport + codec + validation cost:
state only, and with two 224x224x3 uint8 cameras; unary Infer and InferStream; plus the codec
alone (observation_to_proto -> bytes -> observation_from_proto) to show where the time goes.
By default the server runs in a separate process, as in deployment (`--server thread` puts it
in this process, where client and server share the GIL). Prints figures only; asserts nothing.

`--tune-malloc` keeps freed buffers of a few hundred KB (images, serialized messages) in glibc's
heap instead of returning them to the OS with munmap and faulting fresh pages in on the next
request, in both processes. On VMs where page faults are expensive this matters; the same
effect is had in deployment with MALLOC_MMAP_THRESHOLD_ / MALLOC_TRIM_THRESHOLD_ (see MALLOC_ENV).

    .venv/bin/python benchmarks/bench_action_server.py --n 3000 [--tune-malloc]
"""

from __future__ import annotations

import argparse
import ctypes
import ctypes.util
import os
import statistics
import sys
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path

import numpy as np

from agentic_exec.observation import STATE_DIM, Observation, observation_from_proto, observation_to_proto
from agentic_exec.processes import server_process
from agentic_exec.v1 import observation_pb2
from services.action_server.client import ActionClient, RemoteBackend
from services.action_server.server import ServerConfig, start_server
from services.backends.constant import ConstantBackend, parse_cameras

ROOT = Path(__file__).resolve().parents[1]
CASES = {"state only": "", "2 x 224x224x3 uint8": "agentview:224x224,wrist:224x224"}
#: glibc settings of --tune-malloc: allocations under 32 MiB from the heap, heap trimmed past 256 MiB.
MALLOC_ENV = {"MALLOC_MMAP_THRESHOLD_": str(32 << 20), "MALLOC_TRIM_THRESHOLD_": str(256 << 20)}
_M_TRIM_THRESHOLD, _M_MMAP_THRESHOLD = -1, -3  # mallopt parameter numbers from <malloc.h>


def tune_malloc() -> None:
    """Apply MALLOC_ENV to this (already running) process through mallopt(3); glibc only."""
    libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
    for param, name in ((_M_MMAP_THRESHOLD, "MALLOC_MMAP_THRESHOLD_"), (_M_TRIM_THRESHOLD, "MALLOC_TRIM_THRESHOLD_")):
        if libc.mallopt(param, int(MALLOC_ENV[name])) != 1:
            raise SystemExit(f"mallopt({name}) failed; --tune-malloc needs glibc")


def _observation(cameras: str) -> Observation:
    rng = np.random.default_rng(0)
    return Observation(
        state=rng.standard_normal(STATE_DIM).astype(np.float32),
        instruction="put the bowl on the plate",
        task_id="libero_spatial/0",
        episode_id="bench",
        images={n: rng.integers(0, 256, (h, w, 3), dtype=np.uint8) for n, (h, w) in parse_cameras(cameras).items()},
    )


def _time(call: Callable[[], object], n: int, warmup: int) -> list[float]:
    """Milliseconds per call, after `warmup` untimed calls."""
    for _ in range(warmup):
        call()
    samples = []
    for _ in range(n):
        start = time.perf_counter_ns()
        call()
        samples.append((time.perf_counter_ns() - start) / 1e6)
    return samples


@contextmanager
def _server(cameras: str, mode: str, env: dict[str, str]) -> Iterator[str]:
    """An action server with the constant backend; yields its address."""
    options = {"cameras": cameras} if cameras else {}
    if mode == "thread":
        running = start_server(ServerConfig(port=0, backend="constant", backend_options=options))
        try:
            yield running.address
        finally:
            running.stop(0)
        return
    camera_args = ["--option", f"cameras={cameras}"] if cameras else []
    with server_process("serve", "--backend", "constant", "--port", "0", *camera_args, env=env) as address:
        yield address


def _stats(samples: list[float]) -> tuple[float, float, float]:
    p50, p99 = np.percentile(samples, [50, 99])
    return float(p50), float(p99), statistics.fmean(samples)


Row = tuple[str, str, list[float]]


def measure_case(
    case: str, cameras: str, n: int, warmup: int, server_mode: str, server_env: dict[str, str]
) -> list[Row]:
    """The rows of one case: in process, codec only, a trivial rpc, unary Infer, InferStream."""
    obs = _observation(cameras)
    backend = ConstantBackend(cameras=cameras or None)
    backend.reset(obs.episode_id, obs.task_id)
    meta = backend.metadata()

    def codec() -> None:
        wire = observation_pb2.Observation.FromString(observation_to_proto(obs).SerializeToString())
        observation_from_proto(wire, state_dim=meta.state_dim, cameras=meta.cameras)

    rows = [
        (case, "in-process backend.infer", _time(lambda: backend.infer(obs), n, warmup)),
        (case, "codec only (no network)", _time(codec, n, warmup)),
    ]
    with _server(cameras, server_mode, server_env) as address, ActionClient(address, timeout_s=10.0) as client:
        client.wait_ready(30.0)
        client.reset(obs.episode_id, obs.task_id)
        # The cheapest rpc there is (a cached reply): the transport's own floor on this machine.
        rows.append((case, "gRPC GetMetadata (floor)", _time(client.metadata, n, warmup)))
        rows.append((case, "gRPC unary Infer", _time(lambda: client.infer(obs), n, warmup)))
        # As workers call it: RemoteBackend over one reused InferStream.
        streamed = RemoteBackend(address, timeout_s=10.0)
        try:
            rows.append((case, "gRPC InferStream", _time(lambda: streamed.infer(obs), n, warmup)))
        finally:
            streamed.close()
    return rows


def print_table(rows: list[Row]) -> None:
    baseline = {case: _stats(samples)[0] for case, mode, samples in rows if mode.startswith("in-process")}
    header = f"{'case':<22}{'mode':<27}{'p50 ms':>9}{'p99 ms':>9}{'mean ms':>9}{'+p50 ms':>10}{'p50 ratio':>11}"
    print(header)
    print("-" * len(header))
    for case, mode, samples in rows:
        p50, p99, mean = _stats(samples)
        over = p50 - baseline[case]
        print(f"{case:<22}{mode:<27}{p50:>9.3f}{p99:>9.3f}{mean:>9.3f}{over:>10.3f}{p50 / baseline[case]:>10.0f}x")
    print("(+p50 ms: p50 minus the in-process p50 of the same case; target <= 1 ms for the image case)")


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--n", type=int, default=3000, help="timed calls per row")
    parser.add_argument("--warmup", type=int, default=300, help="untimed calls before each row")
    parser.add_argument(
        "--server",
        choices=["process", "thread"],
        default="process",
        help="run the server in a child process (as deployed) or in a thread of this process",
    )
    parser.add_argument("--tune-malloc", action="store_true", help="keep image-sized buffers in the heap (glibc)")
    args = parser.parse_args()
    if args.n <= 0 or args.warmup < 0:
        parser.error("--n must be positive and --warmup >= 0")
    if args.tune_malloc:
        tune_malloc()
    env = MALLOC_ENV if args.tune_malloc else {}
    rows = [
        row for case, cams in CASES.items() for row in measure_case(case, cams, args.n, args.warmup, args.server, env)
    ]
    print(
        f"ActionServer round trip over loopback, constant backend, server in a {args.server}, n={args.n}, "
        f"malloc {'tuned' if args.tune_malloc else 'default'}, {os.cpu_count()} CPUs"
    )
    print_table(rows)
    return 0


if __name__ == "__main__":
    sys.exit(main())

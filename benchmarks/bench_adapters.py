"""Round-trip overhead of each adapter over our native protocol, with two 224x224x3 uint8 images.

Every server answers at once (no model), in a child process as deployed, on loopback:

- native: our ActionServer (gRPC) over the constant backend asking for agentview and wrist at
  224 x 224, called through `RemoteBackend` (what `--policy-server HOST:PORT` uses);
- openpi: the openpi-protocol websocket server of tests.policy_servers (openpi-client's msgpack,
  a [10, 7] chunk back), called through the `openpi` adapter (the real openpi-client package);
- OpenVLA: the deploy.py-style FastAPI `/act` server with json-numpy, through the `openvla`
  adapter, which sends agentview only but runs OpenVLA's JPEG + Lanczos + centre-crop first.

Each row times `backend.infer(obs)` from the same Observation (the env's images, 224 x 224, so
openpi's resize-with-pad is a no-op); "conversion only" rows time the client-side request
building without the network. Prints figures only; asserts nothing.

    PYTHONPATH=. .venv/bin/python benchmarks/bench_adapters.py --n 500
"""

from __future__ import annotations

import argparse
import contextlib
import multiprocessing as mp
import os
import sys
from collections.abc import Iterator
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))  # the fake servers live with the tests

from bench_action_server import _time  # noqa: E402 - the same timing loop as the native round-trip benchmark

from agentic_exec.contract import STATE_DIM  # noqa: E402
from agentic_exec.observation import Observation  # noqa: E402
from agentic_exec.processes import server_process  # noqa: E402

SIZE = 224
CAMERAS = f"agentview:{SIZE}x{SIZE},wrist:{SIZE}x{SIZE}"


def _observation() -> Observation:
    rng = np.random.default_rng(0)
    state = rng.standard_normal(STATE_DIM).astype(np.float32)
    state[3:7] = [1.0, 0.0, 0.0, 0.0]
    return Observation(
        state=state,
        instruction="put the bowl on the plate",
        task_id="libero_spatial/0",
        episode_id="bench",
        images={c: rng.integers(0, 256, (SIZE, SIZE, 3), dtype=np.uint8) for c in ("agentview", "wrist")},
    )


_CHUNK = np.zeros((10, 7), dtype=np.float32)
_ACTION = np.array([0, 0, 0, 0, 0, 0, 1.0], dtype=np.float32)


def _openpi_reply(request: dict) -> dict:
    return {"actions": _CHUNK}


def _openvla_reply(payload: dict) -> np.ndarray:
    return _ACTION


def _serve_fake(kind: str, ports: mp.Queue, stop: mp.Event) -> None:
    from tests.policy_servers import OpenpiServer, OpenVLAServer

    server = OpenpiServer(_openpi_reply) if kind == "openpi" else OpenVLAServer(_openvla_reply)
    with server:
        ports.put(server.port)
        stop.wait()


@contextlib.contextmanager
def _fake_server(kind: str) -> Iterator[int]:
    ctx = mp.get_context("spawn")
    ports, stop = ctx.Queue(), ctx.Event()
    process = ctx.Process(target=_serve_fake, args=(kind, ports, stop), daemon=True)
    process.start()
    try:
        yield ports.get(timeout=60)
    finally:
        stop.set()
        process.join(10)
        if process.is_alive():
            process.kill()


def measure(n: int, warmup: int) -> list[tuple[str, list[float]]]:
    from services.adapters import backend_for_target
    from services.adapters.openpi import openpi_request
    from services.adapters.openvla import openvla_request

    obs = _observation()
    rows = []

    def run(name: str, target: str) -> None:
        backend = backend_for_target(target, timeout_s=10.0)
        try:
            backend.reset(obs.episode_id, obs.task_id)
            rows.append((name, _time(lambda: backend.infer(obs), n, warmup)))
        finally:
            backend.close()

    with server_process("serve", "--backend", "constant", "--port", "0", "--option", f"cameras={CAMERAS}") as address:
        run("native gRPC (RemoteBackend)", address)
    with _fake_server("openpi") as port:
        run("openpi adapter", f"openpi://127.0.0.1:{port}?render_size={SIZE}")
    rows.append(("  openpi conversion only", _time(lambda: openpi_request(obs), n, warmup)))
    with _fake_server("openvla") as port:
        run("openvla adapter", f"openvla://127.0.0.1:{port}?render_size={SIZE}")
    rows.append(("  openvla conversion only", _time(lambda: openvla_request(obs, None), n, warmup)))
    return rows


def print_table(rows: list[tuple[str, list[float]]]) -> None:
    native = float(np.percentile(rows[0][1], 50))
    header = f"{'path':<30}{'p50 ms':>9}{'p99 ms':>9}{'+p50 vs native':>16}"
    print(header)
    print("-" * len(header))
    for name, samples in rows:
        p50, p99 = (float(v) for v in np.percentile(samples, [50, 99]))
        over = "" if name.startswith(" ") or name.startswith("native") else f"{p50 - native:>+16.3f}"
        print(f"{name:<30}{p50:>9.3f}{p99:>9.3f}{over:>16}")


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--n", type=int, default=1000, help="timed calls per row")
    parser.add_argument("--warmup", type=int, default=100, help="untimed calls before each row")
    args = parser.parse_args()
    if args.n <= 0 or args.warmup < 0:
        parser.error("--n must be positive and --warmup >= 0")
    rows = measure(args.n, args.warmup)
    print(
        f"Adapter round trip over loopback, 2 x {SIZE}x{SIZE}x3 uint8 images, servers answer at once in a child "
        f"process, n={args.n}, {os.cpu_count()} CPUs"
    )
    print_table(rows)
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""The floor under any policy call through gRPC on this machine: the round trip of a bare
exchange (no policy, no decoding) of Infer-sized messages (a 4.3 KB request, a 128 B reply)
between two Python processes on loopback, with the caller busy for `--gap-ms` of CPU between
calls as a worker is with its physics step (a loop that calls back to back keeps both processes
hot and measures less). bench_steps_per_second.py runs the same exchange inside the episode loop
(its "in-process + bare gRPC" arm).

Arms: the server is grpcio's thread-pool server or its asyncio server; the client streams with
the blocking API (a reused stream fed from a queue, as RemoteBackend does) or with the asyncio
API driven from the caller's thread; and, for scale, the same exchange over a plain socket pair
between the same two kinds of process, without gRPC. The arms alternate round by round. Compare the result with
`infer ms/call` of bench_steps_per_second.py minus the in-process call. Prints figures; asserts
nothing.

    python benchmarks/bench_grpc_floor.py --calls 500 --rounds 3
"""

from __future__ import annotations

import argparse
import asyncio
import queue
import socket
import statistics
import subprocess
import sys
import time
from concurrent import futures

import grpc

PAYLOAD = b"x" * 4300
REPLY_BYTES = 128
METHOD = "/bench.Echo/Stream"


def _identity(message: bytes) -> bytes:
    return message


def _bare(requests, context):
    for request in requests:
        yield request[:REPLY_BYTES]


async def _abare(requests, context):
    async for request in requests:
        yield request[:REPLY_BYTES]


def serve(kind: str, port_file: str) -> None:
    """Run a bare server of `kind` ("thread-pool" or "asyncio") on a free port; write the port."""
    handler = grpc.stream_stream_rpc_method_handler(_abare if kind == "asyncio" else _bare, _identity, _identity)
    handlers = (grpc.method_handlers_generic_handler("bench.Echo", {"Stream": handler}),)
    if kind == "thread-pool":
        server = grpc.server(futures.ThreadPoolExecutor(8))
        server.add_generic_rpc_handlers(handlers)
        port = server.add_insecure_port("127.0.0.1:0")
        server.start()
        with open(port_file, "w") as f:
            f.write(str(port))
        server.wait_for_termination()
        return

    async def run() -> None:
        server = grpc.aio.server()
        server.add_generic_rpc_handlers(handlers)
        port = server.add_insecure_port("127.0.0.1:0")
        await server.start()
        with open(port_file, "w") as f:
            f.write(str(port))
        await server.wait_for_termination()

    asyncio.run(run())


def _read_exactly(sock: socket.socket, n: int) -> bytes:
    """`n` bytes from `sock`, or b"" when the peer closed it first."""
    chunks, got = [], 0
    while got < n:
        chunk = sock.recv(n - got)
        if not chunk:
            return b""
        chunks.append(chunk)
        got += len(chunk)
    return b"".join(chunks)


def serve_socket(fd: int) -> None:
    """Answer REPLY_BYTES to every length-prefixed message on the socket `fd`, until it closes."""
    sock = socket.socket(fileno=fd)
    while header := _read_exactly(sock, 4):
        _read_exactly(sock, int.from_bytes(header, "little"))
        sock.sendall(b"\0" * REPLY_BYTES)


def socket_peer() -> tuple[subprocess.Popen, object]:
    """(the process, call(message=PAYLOAD) -> reply): the same exchange over a socket pair."""
    ours, theirs = socket.socketpair()
    fd = theirs.fileno()
    proc = subprocess.Popen([sys.executable, __file__, "--serve", "socket", "--fd", str(fd)], pass_fds=(fd,))
    theirs.close()

    def call(message: bytes = PAYLOAD) -> bytes:
        ours.sendall(len(message).to_bytes(4, "little") + message)
        return _read_exactly(ours, REPLY_BYTES)

    return proc, call


def start(kind: str, port_file: str) -> tuple[subprocess.Popen, str]:
    """Start a bare server of `kind` in its own process; (the process, "127.0.0.1:PORT")."""
    proc = subprocess.Popen([sys.executable, __file__, "--serve", kind, "--port-file", port_file])
    deadline = time.monotonic() + 30
    while time.monotonic() < deadline:
        try:
            with open(port_file) as f:
                port = f.read().strip()
            if port:
                return proc, f"127.0.0.1:{port}"
        except FileNotFoundError:
            pass
        time.sleep(0.05)
    proc.kill()
    raise SystemExit(f"bare server ({kind}) did not start within 30 s")


def blocking_client(target: str, payload: bytes = PAYLOAD):
    """A call(message=payload) -> reply over one reused stream, fed from a queue as RemoteBackend
    feeds its InferStream."""
    channel = grpc.insecure_channel(target)
    requests: queue.SimpleQueue = queue.SimpleQueue()
    replies = channel.stream_stream(METHOD)(iter(requests.get, None))

    def call(message: bytes = payload) -> bytes:
        requests.put(message)
        return next(replies)

    return call


def asyncio_client(target: str):
    loop = asyncio.new_event_loop()

    async def open_stream():
        return grpc.aio.insecure_channel(target).stream_stream(METHOD)()

    stream = loop.run_until_complete(open_stream())

    async def round_trip() -> bytes:
        await stream.write(PAYLOAD)
        return await stream.read()

    return lambda: loop.run_until_complete(round_trip())


def busy(seconds: float) -> None:
    end = time.perf_counter() + seconds
    while time.perf_counter() < end:
        pass


def measure(call, calls: int, gap_s: float) -> float:
    for _ in range(30):
        call()
    total = 0.0
    for _ in range(calls):
        busy(gap_s)
        t0 = time.perf_counter()
        call()
        total += time.perf_counter() - t0
    return total / calls * 1e6


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--calls", type=int, default=500, help="calls per arm and round")
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--gap-ms", type=float, default=7.0, help="caller's CPU work between calls, ms")
    parser.add_argument("--serve", choices=("thread-pool", "asyncio", "socket"), help=argparse.SUPPRESS)
    parser.add_argument("--port-file", help=argparse.SUPPRESS)
    parser.add_argument("--fd", type=int, help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.serve == "socket":
        serve_socket(args.fd)
        return 0
    if args.serve:
        serve(args.serve, args.port_file)
        return 0
    import tempfile

    servers, arms = [], {}
    with tempfile.TemporaryDirectory() as tmp:
        try:
            for kind in ("thread-pool", "asyncio"):
                proc, target = start(kind, f"{tmp}/{kind}.port")
                servers.append(proc)
                arms[f"{kind} server, blocking client"] = blocking_client(target)
                arms[f"{kind} server, asyncio client"] = asyncio_client(target)
            proc, arms["socket pair, no gRPC"] = socket_peer()
            servers.append(proc)
            results: dict[str, list[float]] = {name: [] for name in arms}
            for _ in range(args.rounds):
                for name, call in arms.items():
                    results[name].append(measure(call, args.calls, args.gap_ms / 1e3))
        finally:
            for proc in servers:
                proc.kill()
    print(f"\nround trip, {len(PAYLOAD)} B out, {REPLY_BYTES} B back, {args.gap_ms} ms of caller CPU between calls")
    print(f"{'arm':<38}{'mean us':>9}   per round")
    for name, means in results.items():
        print(f"{name:<38}{statistics.mean(means):>9.0f}   {', '.join(f'{m:.0f}' for m in means)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

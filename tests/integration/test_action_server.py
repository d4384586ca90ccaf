"""A real ActionServer on 127.0.0.1:0 driven over gRPC: rpcs, validation, health, reflection,
client retries and stream matching, and process shutdown on SIGTERM."""

from __future__ import annotations

import dataclasses
import os
import queue
import re
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from concurrent import futures
from pathlib import Path

import grpc
import numpy as np
import pytest
from grpc_health.v1 import health_pb2, health_pb2_grpc
from grpc_reflection.v1alpha import reflection_pb2, reflection_pb2_grpc

from agentic_exec.observation import STATE_DIM, Observation, observation_to_proto
from agentic_exec.v1 import action_server_pb2, action_server_pb2_grpc, tensor_pb2
from services.action_server.backend import BackendError
from services.action_server.client import ActionClient, ActionServerError, RemoteBackend
from services.action_server.server import RunningServer, ServerConfig, start_server
from services.action_server.servicer import SERVICE_NAME, ActionServerServicer
from services.backends.constant import ConstantBackend

ROOT = Path(__file__).resolve().parents[2]
CAMERAS = {"agentview": (32, 32), "wrist": (24, 20)}
INVALID = grpc.StatusCode.INVALID_ARGUMENT


def _obs(episode_id: str = "ep", step: int = 0, cameras=CAMERAS, **changes) -> Observation:
    fields = dict(
        state=np.zeros(STATE_DIM, np.float32),
        task_id="libero_spatial/0",
        episode_id=episode_id,
        step=step,
        images={name: np.full((h, w, 3), 9, np.uint8) for name, (h, w) in cameras.items()},
    )
    fields.update(changes)
    return Observation(**fields)


def _free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


class ProbeBackend(ConstantBackend):
    """State-only test backend whose answer is chosen by obs.instruction: "slow" sleeps 0.6 s,
    "shape"/"nan"/"list" return a broken chunk, "crash" raises, "refuse" raises BackendError;
    otherwise the single row is filled with obs.step (so a reply shows which step it answers)."""

    def __init__(self, privileged: bool = False) -> None:
        super().__init__(action_dim=7, chunk_size=1)
        self._meta = dataclasses.replace(self._meta, backend="probe", requires_privileged_state=privileged)

    def infer(self, obs: Observation):
        mode = obs.instruction
        if mode == "slow":
            time.sleep(0.6)
        answers: dict[str, Callable[[], object]] = {
            "shape": lambda: np.zeros((2, 7), np.float32),
            "nan": lambda: np.full((1, 7), np.nan, np.float32),
            "list": lambda: [[0.0] * 7],
        }
        if mode == "crash":
            raise RuntimeError("boom")
        if mode == "refuse":
            raise BackendError("task not supported")
        return answers.get(mode, lambda: np.full((1, 7), obs.step, np.float32))()


@pytest.fixture(scope="module")
def server() -> Iterator[RunningServer]:
    cameras = ",".join(f"{n}:{h}x{w}" for n, (h, w) in CAMERAS.items())
    cfg = ServerConfig(port=0, backend="constant", backend_options={"cameras": cameras, "chunk_size": 4, "value": 0.25})
    running = start_server(cfg)
    yield running
    running.stop(0)


@pytest.fixture(scope="module")
def probe_server() -> Iterator[RunningServer]:
    running = start_server(ServerConfig(port=0, backend="probe"), backend=ProbeBackend())
    yield running
    running.stop(0)


@pytest.fixture
def client(server: RunningServer) -> Iterator[ActionClient]:
    with ActionClient(server.address, timeout_s=5.0, retries=0) as c:
        yield c


@pytest.fixture
def stub(server: RunningServer) -> Iterator[action_server_pb2_grpc.ActionServerStub]:
    with grpc.insecure_channel(server.address) as channel:
        yield action_server_pb2_grpc.ActionServerStub(channel)


def _assert_still_serving(client: ActionClient) -> None:
    client.reset("healthy", "libero_spatial/0")
    np.testing.assert_array_equal(client.infer(_obs("healthy")), np.full((4, 7), 0.25, np.float32))


# --- rpcs -----------------------------------------------------------------------------------


def test_metadata(client: ActionClient) -> None:
    meta = client.metadata()
    assert (meta.backend, meta.version, meta.action_dim, meta.chunk_size) == ("constant", "1", 7, 4)
    assert [(c.name, c.height, c.width) for c in meta.cameras] == [("agentview", 32, 32), ("wrist", 24, 20)]
    assert [(f.name, f.start, f.size) for f in meta.state_layout][0] == ("eef_pos", 0, 3)
    assert sum(f.size for f in meta.state_layout) == STATE_DIM
    assert not meta.requires_privileged_state
    assert meta.settings["value"] == "0.25"


def test_reset_then_infer(client: ActionClient) -> None:
    client.reset("ep-a", "libero_spatial/0", seed=3)
    actions = client.infer(_obs("ep-a", step=2))
    assert actions.dtype == np.float32 and actions.shape == (4, 7)
    np.testing.assert_array_equal(actions, 0.25)
    client.reset("ep-a")  # a known episode restarts without repeating its task_id


def test_infer_response_echoes_request(client: ActionClient, stub) -> None:
    client.reset("ep-echo", "libero_spatial/0")
    request = action_server_pb2.InferRequest(request_id=41, observation=observation_to_proto(_obs("ep-echo", step=7)))
    reply = stub.Infer(request, timeout=5)
    assert (reply.request_id, reply.episode_id, reply.step) == (41, "ep-echo", 7)
    assert reply.infer_ms >= 0.0


def test_infer_stream_raw_in_order(client: ActionClient, stub) -> None:
    client.reset("ep-s", "libero_spatial/0")
    requests = [
        action_server_pb2.InferRequest(request_id=100 + i, observation=observation_to_proto(_obs("ep-s", step=i)))
        for i in range(6)
    ]
    replies = list(stub.InferStream(iter(requests), timeout=10))
    assert [(r.request_id, r.episode_id, r.step) for r in replies] == [(100 + i, "ep-s", i) for i in range(6)]


def test_remote_backend_streams_images_and_chunks(server: RunningServer) -> None:
    backend = RemoteBackend(server.address, timeout_s=5.0, retries=0)
    try:
        backend.reset("ep-sc", "libero_spatial/0")
        for step in range(5):
            np.testing.assert_array_equal(backend.infer(_obs("ep-sc", step=step)), np.full((4, 7), 0.25))
        assert backend.stream.opened == 1
    finally:
        backend.close()


# --- validation: every bad request fails alone, the server keeps serving ------------------------


def _malformed_state(m) -> None:
    m.state.data = b"\0" * 3


def _unspecified_image_dtype(m) -> None:
    m.images["wrist"].dtype = tensor_pb2.DTYPE_UNSPECIFIED


def _short_state(m) -> None:
    m.state.CopyFrom(observation_to_proto(_obs(state=np.zeros(STATE_DIM - 1, np.float32))).state)


def _wrong_image_shape(m) -> None:
    m.images["agentview"].CopyFrom(observation_to_proto(_obs(cameras={"agentview": (16, 64)})).images["agentview"])


def _non_finite_state(m) -> None:
    m.state.CopyFrom(observation_to_proto(_obs(state=np.full(STATE_DIM, np.inf, np.float32))).state)


# case -> (change to a good observation message, expected part of the error message)
BAD_OBSERVATIONS: dict[str, tuple[Callable, str]] = {
    "malformed-tensor": (_malformed_state, "observation.state: 3 bytes"),
    "unspecified-dtype": (_unspecified_image_dtype, "dtype is unspecified"),
    "state-dim": (_short_state, "shape [15], expected [16]"),
    "image-shape": (_wrong_image_shape, "shape [16, 64, 3], expected [32, 32, 3]"),
    "missing-camera": (lambda m: m.images.pop("wrist"), "lacks camera 'wrist'"),
    "unknown-episode": (lambda m: setattr(m, "episode_id", "never-reset"), "unknown episode 'never-reset'"),
    "non-finite-state": (_non_finite_state, "non-finite"),
    "task-mismatch": (lambda m: setattr(m, "task_id", "libero_goal/1"), "differs from 'libero_spatial/0'"),
}


@pytest.mark.parametrize("case", list(BAD_OBSERVATIONS))
def test_bad_observation_is_invalid_argument(case: str, client: ActionClient, stub) -> None:
    client.reset("ep-bad", "libero_spatial/0")
    change, match = BAD_OBSERVATIONS[case]
    message = observation_to_proto(_obs("ep-bad"))
    change(message)
    with pytest.raises(grpc.RpcError) as info:
        stub.Infer(action_server_pb2.InferRequest(request_id=1, observation=message), timeout=5)
    assert info.value.code() == INVALID
    assert match in info.value.details()
    _assert_still_serving(client)


def test_missing_observation(client: ActionClient, stub) -> None:
    with pytest.raises(grpc.RpcError) as info:
        stub.Infer(action_server_pb2.InferRequest(request_id=1), timeout=5)
    assert info.value.code() == INVALID and "observation is missing" in info.value.details()
    _assert_still_serving(client)


def test_client_raises_action_server_error(client: ActionClient) -> None:
    with pytest.raises(ActionServerError) as info:
        client.infer(_obs("nobody-reset-me"))
    assert info.value.code == INVALID and info.value.attempts == 1
    assert "Infer failed: INVALID_ARGUMENT: unknown episode 'nobody-reset-me'" in str(info.value)


@pytest.mark.parametrize(
    ("episode_id", "task_id", "match"),
    [("", "libero_spatial/0", "episode_id is empty"), ("brand-new", "", "is new, so task_id is required")],
)
def test_bad_reset(client: ActionClient, episode_id: str, task_id: str, match: str) -> None:
    with pytest.raises(ActionServerError, match=match) as info:
        client.reset(episode_id, task_id)
    assert info.value.code == INVALID
    _assert_still_serving(client)


def test_bad_request_ends_stream_and_a_new_stream_works(server: RunningServer) -> None:
    backend = RemoteBackend(server.address, timeout_s=5.0, retries=0)
    try:
        backend.reset("ep-bs", "libero_spatial/0")
        backend.infer(_obs("ep-bs", step=0))
        with pytest.raises(ActionServerError) as info:
            backend.infer(_obs("ep-bs", step=1, cameras={"agentview": (32, 32)}))
        assert info.value.code == INVALID and "lacks camera 'wrist'" in info.value.details
        assert backend.infer(_obs("ep-bs", step=2)).shape == (4, 7)
        assert backend.stream.opened == 2  # the refused request ended its stream; the next call opened one
    finally:
        backend.close()


class _started:
    """Context manager: a constant-backend server on port 0 with extra config fields."""

    def __init__(self, backend=None, **fields) -> None:
        self.cfg = ServerConfig(port=0, backend="constant", **fields)
        self.backend = backend

    def __enter__(self) -> RunningServer:
        self.running = start_server(self.cfg, backend=self.backend)
        return self.running

    def __exit__(self, *exc_info) -> None:
        self.running.stop(0)


def test_large_images_fit_the_message_limit() -> None:
    # ~8.6 MB per request, twice gRPC's 4 MiB default: both ends must raise their limits.
    big = {"big": (1200, 1200), "b2": (1200, 1200)}
    with (
        _started(backend_options={"cameras": "big:1200x1200,b2:1200x1200"}) as running,
        ActionClient(running.address, retries=0) as c,
    ):
        c.reset("ep-big", "libero_spatial/0")
        assert c.infer(_obs("ep-big", cameras=big)).shape == (1, 7)


def test_episodes_are_bounded_lru() -> None:
    with _started(max_episodes=2) as running, ActionClient(running.address, retries=0) as c:
        for episode in ("a", "b"):
            c.reset(episode, "libero_spatial/0")
        c.infer(_obs("a", cameras={}))  # "a" is now the most recently used
        c.reset("c", "libero_spatial/0")  # evicts "b"
        assert len(running.servicer.episodes) == 2
        c.infer(_obs("a", cameras={}))
        with pytest.raises(ActionServerError, match="unknown episode 'b'"):
            c.infer(_obs("b", cameras={}))


# --- backend failures ----------------------------------------------------------------------


@pytest.mark.parametrize(
    ("mode", "code", "match"),
    [
        ("shape", grpc.StatusCode.INTERNAL, "actions of shape [2, 7], expected [1, 7]"),
        ("nan", grpc.StatusCode.INTERNAL, "non-finite actions"),
        ("list", grpc.StatusCode.INTERNAL, "list, expected a numpy array"),
        ("crash", grpc.StatusCode.INTERNAL, "backend failed: RuntimeError: boom"),
        ("refuse", INVALID, "task not supported"),
    ],
)
def test_backend_failures(probe_server: RunningServer, mode: str, code: grpc.StatusCode, match: str) -> None:
    with ActionClient(probe_server.address, retries=0) as c:
        c.reset("ep-p", "libero_spatial/0")
        with pytest.raises(ActionServerError) as info:
            c.infer(_obs("ep-p", cameras={}, instruction=mode))
        assert info.value.code == code and match in info.value.details
        np.testing.assert_array_equal(c.infer(_obs("ep-p", step=3, cameras={})), np.full((1, 7), 3.0))


def test_privileged_state_required() -> None:
    with _started(backend=ProbeBackend(privileged=True)) as running, ActionClient(running.address, retries=0) as c:
        assert c.metadata().requires_privileged_state
        c.reset("ep-priv", "libero_spatial/0")
        with pytest.raises(ActionServerError, match="requires privileged state") as info:
            c.infer(_obs("ep-priv", cameras={}))
        assert info.value.code == INVALID
        obs = _obs("ep-priv", cameras={}, privileged={"bowl_pos": np.zeros(3, np.float32)})
        assert c.infer(obs).shape == (1, 7)


def test_infer_is_not_retried_after_deadline(probe_server: RunningServer) -> None:
    with ActionClient(probe_server.address, timeout_s=0.2, retries=3) as c:
        c.reset("ep-slow", "libero_spatial/0")
        with pytest.raises(ActionServerError) as info:
            c.infer(_obs("ep-slow", cameras={}, instruction="slow"))
        assert info.value.code == grpc.StatusCode.DEADLINE_EXCEEDED and info.value.attempts == 1


# --- the stream: replies matched by request id ----------------------------------------------


def test_stream_never_takes_the_late_reply_of_a_timed_out_request(probe_server: RunningServer) -> None:
    backend = RemoteBackend(probe_server.address, timeout_s=0.2, retries=0)
    try:
        backend.reset("ep-late", "libero_spatial/0")
        with pytest.raises(ActionServerError) as info:
            backend.infer(_obs("ep-late", step=0, cameras={}, instruction="slow"))
        assert info.value.code == grpc.StatusCode.DEADLINE_EXCEEDED
        backend.stream.timeout_s = 5.0
        # The reply to step 0 comes while step 1 waits, and must not be taken for step 1's.
        np.testing.assert_array_equal(backend.infer(_obs("ep-late", step=1, cameras={})), np.full((1, 7), 1.0))
        np.testing.assert_array_equal(backend.infer(_obs("ep-late", step=2, cameras={})), np.full((1, 7), 2.0))
    finally:
        backend.close()


class _LyingServicer(ActionServerServicer):
    """Answers streams with a wrong request id or step, as a buggy or hostile server might."""

    def __init__(self, backend, lie: str) -> None:
        super().__init__(backend)
        self.lie = lie

    def InferStream(self, request_iterator, context):
        for reply in super().InferStream(request_iterator, context):
            if self.lie == "id":
                reply.request_id += 1
            else:
                reply.step += 1
            yield reply


@pytest.mark.parametrize(
    ("lie", "first", "then"),
    [
        ("id", "reply for request_id 2, expected 1", "reply for request_id 3, expected 2"),
        ("step", "step 1, expected 'ep-lie' step 0", "step 2, expected 'ep-lie' step 1"),
    ],
)
def test_stream_raises_on_mismatched_reply(lie: str, first: str, then: str) -> None:
    from services.grpc_serving import add_standard_services

    server = grpc.server(futures.ThreadPoolExecutor(max_workers=4))
    servicer = _LyingServicer(ConstantBackend(), lie)
    action_server_pb2_grpc.add_ActionServerServicer_to_server(servicer, server)
    add_standard_services(server, SERVICE_NAME)
    port = server.add_insecure_port("127.0.0.1:0")
    server.start()
    backend = RemoteBackend(f"127.0.0.1:{port}", timeout_s=5.0, retries=0)
    try:
        backend.reset("ep-lie", "libero_spatial/0")
        with pytest.raises(ActionServerError, match=first) as info:
            backend.infer(_obs("ep-lie", cameras={}))
        assert info.value.code == grpc.StatusCode.INTERNAL
        with pytest.raises(ActionServerError, match=then):  # never taken as an answer, call after call
            backend.infer(_obs("ep-lie", step=1, cameras={}))
    finally:
        backend.close()
        server.stop(0)


# --- health and reflection -------------------------------------------------------------------


@pytest.mark.parametrize("service", ["", SERVICE_NAME])
def test_health_serving(server: RunningServer, service: str) -> None:
    with grpc.insecure_channel(server.address) as channel:
        reply = health_pb2_grpc.HealthStub(channel).Check(health_pb2.HealthCheckRequest(service=service), timeout=5)
    assert reply.status == health_pb2.HealthCheckResponse.SERVING


def test_reflection_lists_services(server: RunningServer) -> None:
    with grpc.insecure_channel(server.address) as channel:
        stub = reflection_pb2_grpc.ServerReflectionStub(channel)
        requests = [
            reflection_pb2.ServerReflectionRequest(list_services=""),
            reflection_pb2.ServerReflectionRequest(file_containing_symbol=SERVICE_NAME),
        ]
        listing, files = list(stub.ServerReflectionInfo(iter(requests), timeout=5))
    names = {s.name for s in listing.list_services_response.service}
    assert {SERVICE_NAME, "grpc.health.v1.Health"} <= names
    assert files.file_descriptor_response.file_descriptor_proto


# --- client retries and readiness --------------------------------------------------------------


def test_client_retries_until_server_is_up() -> None:
    port = _free_port()
    with (
        ActionClient(f"127.0.0.1:{port}", timeout_s=2.0, retries=40, backoff_s=0.05, max_backoff_s=0.2) as c,
        futures.ThreadPoolExecutor(1) as pool,
    ):
        pending = pool.submit(c.metadata)
        time.sleep(0.5)  # the first attempts fail with UNAVAILABLE
        assert not pending.done()
        running = start_server(ServerConfig(port=port, backend="constant"))
        try:
            assert pending.result(timeout=15).backend == "constant"
            c.wait_ready(5.0)
        finally:
            running.stop(0)


def test_client_gives_up_after_retries() -> None:
    with ActionClient(f"127.0.0.1:{_free_port()}", timeout_s=1.0, retries=2, backoff_s=0.01) as c:
        with pytest.raises(ActionServerError) as info:
            c.metadata()
        assert info.value.code == grpc.StatusCode.UNAVAILABLE and info.value.attempts == 3
        with pytest.raises(ActionServerError, match="not SERVING within 0.3 s"):
            c.wait_ready(0.3)


# --- the process: CLI, SIGTERM ----------------------------------------------------------------


def _spawn_serve(*extra: str) -> tuple[subprocess.Popen, int]:
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    proc = subprocess.Popen(
        [sys.executable, "-m", "agentic_exec.cli", "serve", "--backend", "constant", "--port", "0", *extra],
        cwd=ROOT,
        env=env,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        text=True,
    )
    lines: queue.SimpleQueue = queue.SimpleQueue()
    threading.Thread(target=lambda: [lines.put(line) for line in proc.stderr], daemon=True).start()
    deadline = time.monotonic() + 30
    while time.monotonic() < deadline:
        try:
            line = lines.get(timeout=max(deadline - time.monotonic(), 0.01))
        except queue.Empty:
            break
        if found := re.search(r"listening on 127\.0\.0\.1:(\d+)", line):
            return proc, int(found.group(1))
    proc.kill()
    raise AssertionError("server did not report its port")


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT], ids=["SIGTERM", "SIGINT"])
def test_signal_drains_in_flight_call_and_exits_zero(sig: signal.Signals) -> None:
    proc, port = _spawn_serve("--option", "delay_ms=800", "--grace", "5")
    try:
        with ActionClient(f"127.0.0.1:{port}", timeout_s=10.0, retries=0) as c:
            c.wait_ready(10.0)
            c.reset("ep-term", "libero_spatial/0")
            with futures.ThreadPoolExecutor(1) as pool:
                in_flight = pool.submit(c.infer, _obs("ep-term", cameras={}))
                time.sleep(0.3)
                start = time.monotonic()
                proc.send_signal(sig)
                assert in_flight.result(timeout=10).shape == (1, 7)  # drained, not cut off
        assert proc.wait(timeout=10) == 0
        assert time.monotonic() - start < 5.0
    finally:
        if proc.poll() is None:
            proc.kill()


def test_cli_unknown_backend_exits_2_without_traceback() -> None:
    result = subprocess.run(
        [sys.executable, "-m", "agentic_exec.cli", "serve", "--backend", "no-such-backend", "--port", "0"],
        cwd=ROOT,
        env={**os.environ, "PYTHONPATH": str(ROOT)},
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert result.returncode == 2
    assert "Traceback" not in result.stderr
    assert "unknown backend 'no-such-backend'" in result.stderr and "constant" in result.stderr


# --- RemoteBackend: Infer over one reused InferStream -------------------------------------------


class _CountingServicer(ActionServerServicer):
    """Counts the rpcs it serves, to tell a reused stream from unary calls."""

    def __init__(self, backend) -> None:
        super().__init__(backend)
        self.calls = {"Infer": 0, "InferStream": 0}

    def Infer(self, request, context):
        self.calls["Infer"] += 1
        return super().Infer(request, context)

    def InferStream(self, request_iterator, context):
        self.calls["InferStream"] += 1
        yield from super().InferStream(request_iterator, context)


@pytest.fixture
def counted() -> Iterator[tuple[str, _CountingServicer]]:
    servicer = _CountingServicer(ProbeBackend())
    server = grpc.server(futures.ThreadPoolExecutor(max_workers=8))
    action_server_pb2_grpc.add_ActionServerServicer_to_server(servicer, server)
    from services.grpc_serving import add_standard_services

    add_standard_services(server, SERVICE_NAME)
    port = server.add_insecure_port("127.0.0.1:0")
    server.start()
    yield f"127.0.0.1:{port}", servicer
    server.stop(0)


def test_remote_backend_reuses_one_stream_across_calls_and_episodes(counted) -> None:
    address, servicer = counted
    streamed, unary = RemoteBackend(address, timeout_s=5.0), RemoteBackend(address, timeout_s=5.0, stream=False)
    try:
        for episode in ("ep-a", "ep-b"):
            for backend in (streamed, unary):
                backend.reset(episode, "libero_spatial/0")
            for step in range(5):
                obs = _obs(episode, step=step, cameras={})
                got = streamed.infer(obs)
                np.testing.assert_array_equal(got, unary.infer(obs))
                np.testing.assert_array_equal(got, np.full((1, 7), step, np.float32))
        assert servicer.calls == {"Infer": 10, "InferStream": 1} and streamed.stream.opened == 1
    finally:
        streamed.close()
        unary.close()


def test_remote_backend_stream_failures_keep_the_unary_rules(counted) -> None:
    address, servicer = counted
    backend = RemoteBackend(address, timeout_s=0.3, retries=0)
    try:
        backend.reset("ep", "libero_spatial/0")
        # A refused request ends that stream (INVALID_ARGUMENT); the next call opens a new one.
        with pytest.raises(ActionServerError) as info:
            backend.infer(_obs("never-reset", cameras={}))
        assert info.value.code == INVALID and "unknown episode" in info.value.details
        np.testing.assert_array_equal(backend.infer(_obs("ep", step=1, cameras={})), np.full((1, 7), 1.0))
        assert backend.stream.opened == 2
        # A call past its deadline raises DEADLINE_EXCEEDED (not retried); its late reply never
        # answers a later call, which goes over a new stream.
        start = time.monotonic()
        with pytest.raises(ActionServerError) as info:
            backend.infer(_obs("ep", step=2, cameras={}, instruction="slow"))
        assert info.value.code == grpc.StatusCode.DEADLINE_EXCEEDED and time.monotonic() - start < 0.6
        time.sleep(0.4)  # the slow reply would have come by now
        np.testing.assert_array_equal(backend.infer(_obs("ep", step=3, cameras={})), np.full((1, 7), 3.0))
        assert backend.stream.opened == 3 and servicer.calls["Infer"] == 0
    finally:
        backend.close()


def test_remote_backend_retries_a_lost_server_as_unary_then_raises_unavailable() -> None:
    port = _free_port()
    running = start_server(ServerConfig(port=port, backend="probe"), backend=ProbeBackend())
    backend = RemoteBackend(f"127.0.0.1:{port}", timeout_s=2.0, retries=2, backoff_s=0.01)
    try:
        backend.reset("ep", "libero_spatial/0")
        np.testing.assert_array_equal(backend.infer(_obs("ep", cameras={})), np.zeros((1, 7)))
        running.stop(0)
        with pytest.raises(ActionServerError) as info:
            backend.infer(_obs("ep", step=1, cameras={}))
        # The stream failed, then the unary path's 1 + 2 attempts: the code the reconnect logic reads.
        assert info.value.code == grpc.StatusCode.UNAVAILABLE and info.value.attempts == 3
    finally:
        backend.close()

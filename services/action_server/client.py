"""Client for the ActionServer: unary calls with deadlines and retries (`ActionClient`), and
`RemoteBackend`, the client as a `PolicyBackend` (a remote server used wherever a local backend
is), whose Infer calls go over one InferStream (`ReusedInferStream`, the only streaming client).

Retry policy (see ActionClient): every call carries a deadline of `timeout_s`. UNAVAILABLE
(server not up yet, connection dropped) is retried with exponential backoff for every rpc.
DEADLINE_EXCEEDED is retried only for GetMetadata and Reset: both are idempotent (Reset of
the same episode with the same seed restarts it to the same state). Infer is not, because a
backend may have consumed per-episode state (a queued action, a noise draw) for a call whose
reply was lost, so a timed-out Infer raises. Every other status raises at once.

RemoteBackend sends its Infer calls over one InferStream it keeps open across calls and
episodes (`ReusedInferStream`), read in the caller's own thread: a closed-loop policy makes one
call per control step, and a message on an open stream costs the server fewer thread hand-offs
than a unary call (docs/protocol.md). Its failures keep the unary rules: a timeout raises
DEADLINE_EXCEEDED, UNAVAILABLE is retried as a unary Infer with backoff, anything else raises;
the broken stream is dropped and the next call opens a new one.
"""

from __future__ import annotations

import itertools
import logging
import queue
import threading
import time

import grpc
import numpy as np
from grpc_health.v1 import health_pb2, health_pb2_grpc

from agentic_exec.contract import BackendMetadata
from agentic_exec.observation import Observation, observation_to_proto
from agentic_exec.policy import PolicyBackend
from agentic_exec.tensor import TensorError, decode_tensor
from agentic_exec.v1 import action_server_pb2, action_server_pb2_grpc, observation_pb2
from services.action_server.metadata import metadata_from_proto
from services.grpc_serving import DEFAULT_MAX_MESSAGE_BYTES, channel_options, open_channel

log = logging.getLogger(__name__)

SERVICE_NAME = action_server_pb2.DESCRIPTOR.services_by_name["ActionServer"].full_name

ObservationLike = Observation | observation_pb2.Observation


class ActionServerError(RuntimeError):
    """An ActionServer call failed: `code` is the grpc.StatusCode, `details` the server's message
    (or the client's, for a reply that does not match its request)."""

    def __init__(self, method: str, code: grpc.StatusCode, details: str, attempts: int = 1) -> None:
        self.method, self.code, self.details, self.attempts = method, code, details or "", attempts
        tries = f" after {attempts} attempts" if attempts > 1 else ""
        super().__init__(f"ActionServer.{method} failed{tries}: {code.name}: {self.details}")


def infer_request(request_id: int, obs: ObservationLike) -> action_server_pb2.InferRequest:
    """The InferRequest for `obs`, its observation encoded in place (not built, then copied)."""
    request = action_server_pb2.InferRequest(request_id=request_id)
    if isinstance(obs, observation_pb2.Observation):
        request.observation.CopyFrom(obs)
    else:
        observation_to_proto(obs, into=request.observation)
    return request


def _actions_of(method: str, response: action_server_pb2.InferResponse, request_id: int, message) -> np.ndarray:
    """The reply's actions as a read-only float32 [chunk, action_dim] array, after checking it
    answers `request_id` for the same episode and step."""
    if response.request_id != request_id:
        raise ActionServerError(
            method, grpc.StatusCode.INTERNAL, f"reply for request_id {response.request_id}, expected {request_id}"
        )
    if (response.episode_id, response.step) != (message.episode_id, message.step):
        raise ActionServerError(
            method,
            grpc.StatusCode.INTERNAL,
            f"reply for episode {response.episode_id!r} step {response.step}, "
            f"expected {message.episode_id!r} step {message.step}",
        )
    try:
        return decode_tensor(response.actions, name="response.actions", dtype=np.float32, shape=(None, None))
    except TensorError as exc:
        raise ActionServerError(method, grpc.StatusCode.INTERNAL, str(exc)) from exc


class ActionClient:
    """Blocking client of one ActionServer at `target` ("host:port").

    Each call has a deadline of `timeout_s`; retriable failures (module docstring) are retried
    up to `retries` times, sleeping `backoff_s * 2**attempt` (at most `max_backoff_s`) between
    tries, so a call may take about (retries + 1) * timeout_s in the worst case. Failures raise
    ActionServerError. Thread-safe; use as a context manager or call close().
    """

    def __init__(
        self,
        target: str,
        *,
        timeout_s: float = 5.0,
        retries: int = 3,
        backoff_s: float = 0.05,
        max_backoff_s: float = 1.0,
        max_message_bytes: int = DEFAULT_MAX_MESSAGE_BYTES,
    ) -> None:
        if timeout_s <= 0 or retries < 0 or backoff_s < 0 or max_backoff_s < 0:
            raise ValueError(
                f"need timeout_s > 0 and retries, backoff_s, max_backoff_s >= 0; got timeout_s={timeout_s}, "
                f"retries={retries}, backoff_s={backoff_s}, max_backoff_s={max_backoff_s}"
            )
        self.target, self.timeout_s, self.retries = target, timeout_s, retries
        self.backoff_s, self.max_backoff_s = backoff_s, max_backoff_s
        self._channel = open_channel(target, channel_options(max_message_bytes, max_backoff_s))
        self._stub = action_server_pb2_grpc.ActionServerStub(self._channel)
        self._health = health_pb2_grpc.HealthStub(self._channel)
        self._ids = itertools.count(1)

    # --- rpcs -------------------------------------------------------------------------------

    def metadata(self) -> action_server_pb2.PolicyMetadata:
        """The policy's PolicyMetadata (action_dim, chunk_size, cameras, state layout, ...)."""
        return self._call(
            "GetMetadata", self._stub.GetMetadata, action_server_pb2.GetMetadataRequest(), idempotent=True
        )

    def reset(self, episode_id: str, task_id: str = "", seed: int = 0) -> None:
        """Start or restart `episode_id`; `task_id` is required when the episode is new."""
        request = action_server_pb2.ResetRequest(episode_id=episode_id, task_id=task_id, seed=seed)
        self._call("Reset", self._stub.Reset, request, idempotent=True)

    def infer(self, obs: ObservationLike) -> np.ndarray:
        """Actions for one observation: read-only float32 array [chunk, action_dim], row 0 first."""
        request_id = next(self._ids)
        request = infer_request(request_id, obs)
        response = self._call("Infer", self._stub.Infer, request, idempotent=False)
        return _actions_of("Infer", response, request_id, request.observation)

    def wait_ready(self, timeout_s: float = 10.0, service: str = SERVICE_NAME) -> None:
        """Block until the health service reports `service` SERVING; ActionServerError after `timeout_s`."""
        deadline = time.monotonic() + timeout_s
        last = "no answer"
        while (remaining := deadline - time.monotonic()) > 0:
            try:
                # wait_for_ready: wait for the channel to connect instead of failing fast.
                reply = self._health.Check(
                    health_pb2.HealthCheckRequest(service=service), timeout=remaining, wait_for_ready=True
                )
                if reply.status == health_pb2.HealthCheckResponse.SERVING:
                    return
                last = health_pb2.HealthCheckResponse.ServingStatus.Name(reply.status)
            except grpc.RpcError as exc:
                last = f"{exc.code().name}: {exc.details()}"
            time.sleep(min(0.05, max(remaining, 0.0)))
        raise ActionServerError(
            "wait_ready", grpc.StatusCode.DEADLINE_EXCEEDED, f"{self.target} not SERVING within {timeout_s} s ({last})"
        )

    def close(self) -> None:
        self._channel.close()

    def __enter__(self) -> ActionClient:
        return self

    def __exit__(self, *exc_info) -> None:
        self.close()

    # --- helpers ----------------------------------------------------------------------------

    def _call(self, method: str, rpc, request, *, idempotent: bool):
        for attempt in itertools.count():
            try:
                return rpc(request, timeout=self.timeout_s)
            except grpc.RpcError as exc:
                code = exc.code()
                retriable = code == grpc.StatusCode.UNAVAILABLE or (
                    idempotent and code == grpc.StatusCode.DEADLINE_EXCEEDED
                )
                if not retriable or attempt >= self.retries:
                    raise ActionServerError(method, code, exc.details(), attempts=attempt + 1) from exc
                delay = min(self.max_backoff_s, self.backoff_s * 2**attempt)
                log.debug("%s: %s, retry %d in %.2f s", method, code.name, attempt + 1, delay)
                time.sleep(delay)
        raise AssertionError("unreachable")


_END = object()


class ReusedInferStream:
    """One InferStream used as a sequence of calls: `call(request)` sends a request and returns
    its reply, read in the caller's thread (no reader thread to hand the reply over).

    The stream opens on the first call and stays open across calls and episodes; a failed call
    drops it (raising the grpc.RpcError) and the next call opens a new one, so a late reply can
    never answer a later request. The deadline: a watchdog thread, asleep but for a check every
    `timeout_s / 10` (at most 0.5 s), cancels a call pending longer than `timeout_s`; the call then
    raises with `timed_out` set. One call at a time (a lock serialises callers)."""

    def __init__(self, stub: action_server_pb2_grpc.ActionServerStub, timeout_s: float) -> None:
        self._stub, self.timeout_s = stub, timeout_s
        self._requests: queue.SimpleQueue | None = None
        self._replies = None
        self._since: float | None = None  # monotonic start of the pending call
        self.timed_out = False
        #: Streams opened so far (a new one after each failure).
        self.opened = 0
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._watchdog: threading.Thread | None = None

    def call(self, request: action_server_pb2.InferRequest) -> action_server_pb2.InferResponse:
        """The reply to `request`; grpc.RpcError when the stream fails (`timed_out` says whether
        the deadline cancelled it), also when the server ends the stream without a reply."""
        with self._lock:
            if self._stop.is_set():
                raise _StreamClosed()
            if self._replies is None:
                self._open()
            self.timed_out = False
            self._since = time.monotonic()
            try:
                self._requests.put(request)
                return next(self._replies)
            except StopIteration:
                self._drop()
                raise _StreamClosed() from None
            except grpc.RpcError:
                self._drop()
                raise
            finally:
                self._since = None

    def close(self) -> None:
        """Half-close the stream and cancel it; stop the watchdog. Later calls raise."""
        self._stop.set()
        with self._lock:
            self._drop()

    def _open(self) -> None:
        self._requests = queue.SimpleQueue()
        self._replies = self._stub.InferStream(iter(self._requests.get, _END))
        self.opened += 1
        if self._watchdog is None:
            self._watchdog = threading.Thread(target=self._watch, name="infer-stream-deadline", daemon=True)
            self._watchdog.start()

    def _drop(self) -> None:
        if self._replies is not None:
            self._requests.put(_END)
            self._replies.cancel()
        self._requests = self._replies = None

    def _watch(self) -> None:
        period = min(self.timeout_s / 10, 0.5)
        while not self._stop.wait(period):
            since, replies = self._since, self._replies
            overdue = since is not None and time.monotonic() - since > self.timeout_s
            if overdue and replies is not None and self._since is since:  # still the same call
                self.timed_out = True
                replies.cancel()  # the waiting next() raises CANCELLED


class _StreamClosed(grpc.RpcError):
    """The stream ended without a reply (server closed it, or close() was called)."""

    def code(self) -> grpc.StatusCode:
        return grpc.StatusCode.UNAVAILABLE

    def details(self) -> str:
        return "InferStream ended without a reply"


class RemoteBackend(PolicyBackend):
    """An action server at `target` as a PolicyBackend. Waits until the server is SERVING (at
    most `ready_timeout_s`, default 3 x timeout_s) and reads its metadata once.

    `stream=True` (the default): Infer calls go over one reused InferStream (ReusedInferStream,
    module docstring); False: unary Infer. Either way each call has a deadline of `timeout_s`
    and UNAVAILABLE is retried (see ActionClient); the replies are the same."""

    def __init__(
        self,
        target: str,
        *,
        timeout_s: float = 10.0,
        ready_timeout_s: float | None = None,
        stream: bool = True,
        **options,
    ):
        self.target = target
        self.client = ActionClient(target, timeout_s=timeout_s, **options)
        try:
            self.client.wait_ready(timeout_s=3 * timeout_s if ready_timeout_s is None else ready_timeout_s)
            self._meta = metadata_from_proto(self.client.metadata())
        except BaseException:
            self.client.close()
            raise
        self.stream = ReusedInferStream(self.client._stub, timeout_s) if stream else None

    def metadata(self) -> BackendMetadata:
        return self._meta

    def reset(self, episode_id: str, task_id: str, seed: int = 0) -> None:
        self.client.reset(episode_id, task_id, seed)

    def infer(self, obs: Observation) -> np.ndarray:
        if self.stream is None:
            return self.client.infer(obs)
        request_id = next(self.client._ids)
        request = infer_request(request_id, obs)
        try:
            response = self.stream.call(request)
        except grpc.RpcError as exc:
            if self.stream.timed_out:
                raise ActionServerError(
                    "InferStream", grpc.StatusCode.DEADLINE_EXCEEDED, f"no reply within {self.stream.timeout_s} s"
                ) from None
            if exc.code() != grpc.StatusCode.UNAVAILABLE:
                raise ActionServerError("InferStream", exc.code(), exc.details()) from None
            # Server not up or gone: the unary path's retries with backoff (module docstring).
            response = self.client._call("Infer", self.client._stub.Infer, request, idempotent=False)
        return _actions_of("InferStream", response, request_id, request.observation)

    def close(self) -> None:
        if self.stream is not None:
            self.stream.close()
        self.client.close()

"""Client for the ActionServer: unary calls with deadlines and retries, a streaming helper, and
`RemoteBackend`, the client as a `PolicyBackend` (a remote server used wherever a local backend is).

Retry policy (see ActionClient): every call carries a deadline of `timeout_s`. UNAVAILABLE
(server not up yet, connection dropped) is retried with exponential backoff for every rpc.
DEADLINE_EXCEEDED is retried only for GetMetadata and Reset: both are idempotent (Reset of
the same episode with the same seed restarts it to the same state). Infer is not, because a
backend may have consumed per-episode state (a queued action, a noise draw) for a call whose
reply was lost, so a timed-out Infer raises. Every other status raises at once. Streams
(InferStreamClient) are never retried: a failed stream raises and a new one must be opened.
"""

from __future__ import annotations

import itertools
import logging
import queue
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
from services.grpc_streams import BidiStream, StreamEnded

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


def _as_proto(obs: ObservationLike) -> observation_pb2.Observation:
    return obs if isinstance(obs, observation_pb2.Observation) else observation_to_proto(obs)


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
        message = _as_proto(obs)
        request_id = next(self._ids)
        request = action_server_pb2.InferRequest(request_id=request_id, observation=message)
        response = self._call("Infer", self._stub.Infer, request, idempotent=False)
        return _actions_of("Infer", response, request_id, message)

    def stream(self, timeout_s: float | None = None) -> InferStreamClient:
        """Open an InferStream (see InferStreamClient)."""
        return InferStreamClient(self, timeout_s=timeout_s)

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


class InferStreamClient:
    """One InferStream: `infer(obs)` sends a request with the next request_id (1, 2, ...) and
    returns the reply that carries that id.

    Each `infer` waits at most `timeout_s`; on timeout it raises DEADLINE_EXCEEDED and the
    request is abandoned: its late reply, when it comes, is discarded, never returned for a
    later step. A reply for an id never sent (or a mismatched episode/step) breaks the stream:
    it is cancelled and every later call raises. A server error (e.g. INVALID_ARGUMENT) ends
    the stream likewise; open a new one. Not thread-safe: one caller at a time.
    """

    def __init__(self, client: ActionClient, timeout_s: float | None = None) -> None:
        self.timeout_s = client.timeout_s if timeout_s is None else timeout_s
        self._stream = BidiStream(client._stub.InferStream, name="infer-stream-reader")
        self._ids = itertools.count(1)
        self._abandoned: set[int] = set()
        self._error: ActionServerError | None = None
        self._closed = False

    def _fail(self, error: ActionServerError) -> ActionServerError:
        self._error = error
        self._stream.cancel()
        return error

    def infer(self, obs: ObservationLike) -> np.ndarray:
        """Actions for `obs`, as ActionClient.infer; raises ActionServerError on failure."""
        if self._error is not None:
            raise self._error
        if self._closed:
            raise ActionServerError("InferStream", grpc.StatusCode.CANCELLED, "stream is closed")
        message = _as_proto(obs)
        request_id = next(self._ids)
        self._stream.send(action_server_pb2.InferRequest(request_id=request_id, observation=message))
        deadline = time.monotonic() + self.timeout_s
        while True:
            try:
                reply = self._stream.receive(timeout=max(deadline - time.monotonic(), 0.0))
            except queue.Empty:
                self._abandoned.add(request_id)
                raise ActionServerError(
                    "InferStream",
                    grpc.StatusCode.DEADLINE_EXCEEDED,
                    f"no reply to request_id {request_id} within {self.timeout_s} s; its late reply will be discarded",
                ) from None
            except StreamEnded:
                raise self._fail(
                    ActionServerError("InferStream", grpc.StatusCode.UNAVAILABLE, "stream ended")
                ) from None
            except grpc.RpcError as exc:
                raise self._fail(ActionServerError("InferStream", exc.code(), exc.details())) from None
            if reply.request_id in self._abandoned:
                self._abandoned.discard(reply.request_id)
                log.info("discarded late reply to abandoned request_id %d", reply.request_id)
                continue
            try:
                return _actions_of("InferStream", reply, request_id, message)
            except ActionServerError as exc:
                raise self._fail(exc) from None

    def close(self) -> None:
        """Half-close the stream and wait briefly for the server to finish; then cancel."""
        if self._closed:
            return
        self._closed = True
        self._stream.close(wait_s=1.0)

    def __enter__(self) -> InferStreamClient:
        return self

    def __exit__(self, *exc_info) -> None:
        self.close()


class RemoteBackend(PolicyBackend):
    """An action server at `target` as a PolicyBackend: unary Infer with a deadline per call,
    retried on UNAVAILABLE (see ActionClient). Waits until the server is SERVING (at most
    `ready_timeout_s`, default 3 x timeout_s) and reads its metadata once."""

    def __init__(self, target: str, *, timeout_s: float = 10.0, ready_timeout_s: float | None = None, **options):
        self.target = target
        self.client = ActionClient(target, timeout_s=timeout_s, **options)
        try:
            self.client.wait_ready(timeout_s=3 * timeout_s if ready_timeout_s is None else ready_timeout_s)
            self._meta = metadata_from_proto(self.client.metadata())
        except BaseException:
            self.client.close()
            raise

    def metadata(self) -> BackendMetadata:
        return self._meta

    def reset(self, episode_id: str, task_id: str, seed: int = 0) -> None:
        self.client.reset(episode_id, task_id, seed)

    def infer(self, obs: Observation) -> np.ndarray:
        return self.client.infer(obs)

    def close(self) -> None:
        self.client.close()

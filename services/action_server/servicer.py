"""ActionServerServicer: translates `agentic_exec.v1.ActionServer` messages and calls a PolicyBackend.

Everything about the policy lives in the backend; this module only validates what crosses
the wire, keeps the set of episodes announced with Reset, and maps errors to status codes:

- a malformed or inconsistent request (bad tensor, wrong shape, missing camera, unknown
  episode, BackendError) -> INVALID_ARGUMENT with a message naming the field;
- a backend that crashes or returns a broken chunk (wrong shape, non-finite) -> INTERNAL.

Neither ends the server: each call fails on its own and the next one is served.

With a Batcher (`--max-batch` > 1) a validated request is handed to it instead of calling the
backend in the gRPC thread, and the thread waits for its batch's answer (batcher.py): a
request whose deadline passes before a batch takes it -> DEADLINE_EXCEEDED.
"""

from __future__ import annotations

import contextlib
import logging
import time
from collections.abc import Iterator

import grpc
import numpy as np

from agentic_exec.observation import Observation, observation_from_proto
from agentic_exec.policy import BackendError, EpisodeTable, PolicyBackend
from agentic_exec.tensor import TensorError, encode_tensor
from agentic_exec.v1 import action_server_pb2, action_server_pb2_grpc
from services.action_server.batcher import Abandoned, Batcher, BatcherClosed, DeadlineExpired
from services.action_server.metadata import metadata_to_proto

log = logging.getLogger(__name__)

SERVICE_NAME = action_server_pb2.DESCRIPTOR.services_by_name["ActionServer"].full_name

#: A call with more time left than this (seconds) has no deadline to speak of (grpc reports a
#: call without one as having a huge time remaining).
_NO_DEADLINE_S = 1e6


def _time_left(context: grpc.ServicerContext) -> float | None:
    """Seconds until the call's deadline (for a stream: the stream's), None without one."""
    remaining = context.time_remaining()
    return None if remaining is None or remaining > _NO_DEADLINE_S else remaining


class ActionServerServicer(action_server_pb2_grpc.ActionServerServicer):
    """The ActionServer over one backend. The backend's metadata is read once, at construction:
    it fixes the state dimension, the cameras and whether privileged state is required.
    `batcher`: batch Infer calls across streams and unary calls (None: each call alone)."""

    def __init__(self, backend: PolicyBackend, max_episodes: int = 4096, batcher: Batcher | None = None) -> None:
        self.backend = backend
        self.batcher = batcher
        self.meta = backend.metadata()
        self.episodes: EpisodeTable[None] = EpisodeTable(max_episodes)
        self._metadata_proto = metadata_to_proto(self.meta)

    # --- rpcs -------------------------------------------------------------------------------

    def Infer(self, request: action_server_pb2.InferRequest, context: grpc.ServicerContext):
        return self._infer(request, context)

    def InferStream(
        self, request_iterator: Iterator[action_server_pb2.InferRequest], context: grpc.ServicerContext
    ) -> Iterator[action_server_pb2.InferResponse]:
        # One request at a time, in arrival order: a response is yielded before the next
        # request is read, so per-episode backend state advances in step order. A bad request
        # aborts the stream (INVALID_ARGUMENT), as the proto documents.
        with self.batcher.caller() if self.batcher else contextlib.nullcontext():
            for request in request_iterator:
                yield self._infer(request, context)

    def Reset(self, request: action_server_pb2.ResetRequest, context: grpc.ServicerContext):
        if not request.episode_id:
            context.abort(grpc.StatusCode.INVALID_ARGUMENT, "reset: episode_id is empty")
        task_id = request.task_id or self.episodes.task_of(request.episode_id)
        if not task_id:
            context.abort(
                grpc.StatusCode.INVALID_ARGUMENT,
                f"reset: episode {request.episode_id!r} is new, so task_id is required",
            )
        try:
            self.backend.reset(request.episode_id, task_id, int(request.seed))
        except BackendError as exc:
            context.abort(grpc.StatusCode.INVALID_ARGUMENT, f"reset: {exc}")
        except Exception as exc:
            log.exception("backend.reset failed for episode %r", request.episode_id)
            context.abort(grpc.StatusCode.INTERNAL, f"reset: backend failed: {type(exc).__name__}: {exc}")
        # Registered only after the backend accepted it, so a refused Reset leaves it unknown.
        self.episodes.start(request.episode_id, task_id)
        return action_server_pb2.ResetResponse()

    def GetMetadata(self, request: action_server_pb2.GetMetadataRequest, context: grpc.ServicerContext):
        return self._metadata_proto

    # --- helpers ----------------------------------------------------------------------------

    def _decode(self, request: action_server_pb2.InferRequest, context: grpc.ServicerContext) -> Observation:
        """The request's observation, validated against the metadata and the known episodes."""
        if not request.HasField("observation"):
            context.abort(grpc.StatusCode.INVALID_ARGUMENT, "request.observation is missing")
        message = request.observation
        try:
            obs = observation_from_proto(message, state_dim=self.meta.state_dim, cameras=self.meta.cameras)
        except TensorError as exc:
            context.abort(grpc.StatusCode.INVALID_ARGUMENT, str(exc))
        if self.meta.requires_privileged_state and not obs.privileged:
            context.abort(
                grpc.StatusCode.INVALID_ARGUMENT,
                f"observation.privileged is empty, but backend {self.meta.backend!r} requires privileged state",
            )
        try:
            self.episodes.get(obs.episode_id, obs.task_id)  # catches a client that switched tasks without a Reset
        except BackendError as exc:
            context.abort(grpc.StatusCode.INVALID_ARGUMENT, str(exc))
        return obs

    def _infer(
        self, request: action_server_pb2.InferRequest, context: grpc.ServicerContext
    ) -> action_server_pb2.InferResponse:
        obs = self._decode(request, context)
        start = time.perf_counter()
        try:
            if self.batcher is None:
                actions = self.backend.infer(obs)
                infer_ms = (time.perf_counter() - start) * 1000.0
            else:  # infer_ms: the batch's backend call
                actions, infer_ms = self.batcher.infer(obs, _time_left(context), context.is_active)
        except DeadlineExpired as exc:
            context.abort(grpc.StatusCode.DEADLINE_EXCEEDED, str(exc))
        except Abandoned as exc:
            context.abort(grpc.StatusCode.CANCELLED, str(exc))
        except BatcherClosed as exc:
            context.abort(grpc.StatusCode.UNAVAILABLE, str(exc))
        except BackendError as exc:
            context.abort(grpc.StatusCode.INVALID_ARGUMENT, str(exc))
        except Exception as exc:
            log.exception("backend.infer failed for episode %r step %d", obs.episode_id, obs.step)
            context.abort(grpc.StatusCode.INTERNAL, f"backend failed: {type(exc).__name__}: {exc}")
        problem = self._check_actions(actions)
        if problem:
            log.error("backend %r returned a broken chunk: %s", self.meta.backend, problem)
            context.abort(grpc.StatusCode.INTERNAL, f"backend {self.meta.backend!r} returned {problem}")
        return action_server_pb2.InferResponse(
            request_id=request.request_id,
            actions=encode_tensor(np.asarray(actions, dtype=np.float32)),
            episode_id=obs.episode_id,
            step=obs.step,
            infer_ms=infer_ms,
        )

    def _check_actions(self, actions: object) -> str | None:
        """None when `actions` is a finite numeric [chunk_size, action_dim] array, else what is wrong."""
        want = (self.meta.chunk_size, self.meta.action_dim)
        if not isinstance(actions, np.ndarray):
            return f"{type(actions).__name__}, expected a numpy array of shape {list(want)}"
        if actions.shape != want:
            return f"actions of shape {list(actions.shape)}, expected {list(want)}"
        if not (np.issubdtype(actions.dtype, np.floating) or np.issubdtype(actions.dtype, np.integer)):
            return f"actions of dtype {actions.dtype}, expected float32"
        if not np.all(np.isfinite(actions)):
            return "non-finite actions"
        return None

"""ActionServerServicer: translates `agentic_exec.v1.ActionServer` messages and calls a PolicyBackend.

Everything about the policy lives in the backend; this module only validates what crosses
the wire, keeps the set of episodes announced with Reset, and maps errors to status codes:

- a malformed or inconsistent request (bad tensor, wrong shape, missing camera, unknown
  episode, BackendError) -> INVALID_ARGUMENT with a message naming the field;
- a backend that crashes or returns a broken chunk (wrong shape, non-finite) -> INTERNAL.

Neither ends the server: each call fails on its own and the next one is served.
"""

from __future__ import annotations

import logging
import threading
import time
from collections import OrderedDict
from collections.abc import Iterator

import grpc
import numpy as np

from agentic_exec.observation import Observation, observation_from_proto
from agentic_exec.tensor import TensorError, encode_tensor
from agentic_exec.v1 import action_server_pb2, action_server_pb2_grpc
from services.action_server.backend import BackendError, PolicyBackend
from services.action_server.metadata import metadata_to_proto

log = logging.getLogger(__name__)

SERVICE_NAME = action_server_pb2.DESCRIPTOR.services_by_name["ActionServer"].full_name


class EpisodeRegistry:
    """Episodes announced with Reset, mapped to their task id; bounded, least recently used
    evicted first so a long-running server does not grow without bound. Thread-safe.

    An evicted episode is unknown again: its next observation is refused until it is Reset.
    """

    def __init__(self, capacity: int = 4096) -> None:
        if capacity <= 0:
            raise ValueError(f"capacity must be positive, got {capacity}")
        self.capacity = capacity
        self._tasks: OrderedDict[str, str] = OrderedDict()
        self._lock = threading.Lock()

    def add(self, episode_id: str, task_id: str) -> None:
        with self._lock:
            self._tasks[episode_id] = task_id
            self._tasks.move_to_end(episode_id)
            while len(self._tasks) > self.capacity:
                self._tasks.popitem(last=False)

    def task_of(self, episode_id: str) -> str | None:
        """The episode's task id (marking it recently used), or None for an unknown episode."""
        with self._lock:
            task_id = self._tasks.get(episode_id)
            if task_id is not None:
                self._tasks.move_to_end(episode_id)
            return task_id

    def __len__(self) -> int:
        with self._lock:
            return len(self._tasks)


class ActionServerServicer(action_server_pb2_grpc.ActionServerServicer):
    """The ActionServer over one backend. The backend's metadata is read once, at construction:
    it fixes the state dimension, the cameras and whether privileged state is required."""

    def __init__(self, backend: PolicyBackend, max_episodes: int = 4096) -> None:
        self.backend = backend
        self.meta = backend.metadata()
        self.episodes = EpisodeRegistry(max_episodes)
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
        self.episodes.add(request.episode_id, task_id)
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
        task_id = self.episodes.task_of(obs.episode_id)
        if task_id is None:
            context.abort(
                grpc.StatusCode.INVALID_ARGUMENT, f"unknown episode {obs.episode_id!r}; call Reset before Infer"
            )
        if obs.task_id and obs.task_id != task_id:
            # Catches a client that switched tasks without a Reset.
            context.abort(
                grpc.StatusCode.INVALID_ARGUMENT,
                f"observation.task_id {obs.task_id!r} differs from {task_id!r} given at Reset of {obs.episode_id!r}",
            )
        return obs

    def _infer(
        self, request: action_server_pb2.InferRequest, context: grpc.ServicerContext
    ) -> action_server_pb2.InferResponse:
        obs = self._decode(request, context)
        start = time.perf_counter()
        try:
            actions = self.backend.infer(obs)
        except BackendError as exc:
            context.abort(grpc.StatusCode.INVALID_ARGUMENT, str(exc))
        except Exception as exc:
            log.exception("backend.infer failed for episode %r step %d", obs.episode_id, obs.step)
            context.abort(grpc.StatusCode.INTERNAL, f"backend failed: {type(exc).__name__}: {exc}")
        infer_ms = (time.perf_counter() - start) * 1000.0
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

"""Where a worker's actions come from: a backend in process or an action server over gRPC,
behind one small interface, plus the queue that hands out a chunk's actions in order."""

from __future__ import annotations

import time
from collections import deque
from typing import Protocol

import numpy as np

from agentic_exec.observation import Observation
from services.action_server.backend import BackendMetadata, PolicyBackend
from services.action_server.metadata import metadata_from_proto


class ActionSource(Protocol):
    """The policy as the episode loop sees it."""

    def metadata(self) -> BackendMetadata: ...

    def reset(self, episode_id: str, task_id: str, seed: int = 0) -> None: ...

    def infer(self, obs: Observation) -> np.ndarray: ...


class LocalActionSource:
    """A backend called in process: the baseline a served policy is measured against."""

    def __init__(self, backend: PolicyBackend):
        self.backend = backend

    def metadata(self) -> BackendMetadata:
        return self.backend.metadata()

    def reset(self, episode_id: str, task_id: str, seed: int = 0) -> None:
        self.backend.reset(episode_id, task_id, seed)

    def infer(self, obs: Observation) -> np.ndarray:
        return self.backend.infer(obs)


class ActionQueue:
    """Hands out the rows of action chunks in order; asks the source when it runs dry.

    `drop()` discards queued actions, e.g. after a rollback: they were planned for a state
    the robot is no longer in.
    """

    def __init__(self, source: ActionSource):
        self.source = source
        self._queue: deque[np.ndarray] = deque()
        self.infer_ms: list[float] = []

    def __len__(self) -> int:
        return len(self._queue)

    def next(self, obs: Observation) -> np.ndarray:
        if not self._queue:
            t0 = time.perf_counter()
            chunk = np.asarray(self.source.infer(obs), dtype=np.float32)
            self.infer_ms.append((time.perf_counter() - t0) * 1e3)
            if chunk.ndim != 2 or len(chunk) == 0:
                raise ValueError(f"policy returned actions of shape {chunk.shape}; expected [chunk, action_dim]")
            self._queue.extend(chunk)
        return self._queue.popleft()

    def drop(self) -> int:
        """Discard queued actions; returns how many were dropped."""
        n = len(self._queue)
        self._queue.clear()
        return n


class RemoteActionSource:
    """An action server over gRPC: unary Infer with a deadline per call, retried on UNAVAILABLE."""

    def __init__(self, target: str, timeout_s: float = 10.0):
        from services.action_server.client import ActionClient

        self.client = ActionClient(target, timeout_s=timeout_s)
        self.client.wait_ready(timeout_s=3 * timeout_s)
        self._meta = metadata_from_proto(self.client.metadata())

    def metadata(self) -> BackendMetadata:
        return self._meta

    def reset(self, episode_id: str, task_id: str, seed: int = 0) -> None:
        self.client.reset(episode_id, task_id, seed)

    def infer(self, obs: Observation) -> np.ndarray:
        return self.client.infer(obs)

    def close(self) -> None:
        self.client.close()

"""The one interface of a frozen low-level policy, in process or behind a server.

`PolicyBackend` is to agentic-exec what openpi's `BasePolicy` is to openpi: a model served by
`agentic-exec serve` implements it, the gRPC client of an action server implements it
(`services.action_server.client.RemoteBackend`), and so do the adapters for other policy
servers. The simulation worker's chunk queue wraps any of them, so a local backend and a remote
server are interchangeable everywhere.

`EpisodeTable` is the per-episode bookkeeping every implementation needs (which episodes were
started with `reset`, for which task, least recently used forgotten first), with the checks and
error messages in one place.
"""

from __future__ import annotations

import threading
from abc import ABC, abstractmethod
from collections import OrderedDict
from collections.abc import Sequence
from typing import Generic, TypeVar

import numpy as np

from agentic_exec.contract import BackendMetadata
from agentic_exec.observation import Observation

__all__ = ["BackendError", "BackendMetadata", "EpisodeTable", "PolicyBackend"]


class BackendError(ValueError):
    """A backend refuses an input (unknown task, unknown episode); the message says why."""


class PolicyBackend(ABC):
    """A frozen low-level policy.

    Contract: `reset(episode_id, task_id, seed)` starts or restarts an episode and must be
    called before `infer` sees that episode; `infer(obs)` returns float32 actions of shape
    [metadata.chunk_size, metadata.action_dim]. Implementations raise BackendError for an
    input they refuse. Calls for different episodes may arrive from several threads.

    Batching (optional): `infer_batch(observations)` answers several observations, of
    different episodes, in one call; a backend with a batched path overrides it and sets
    `max_batch` to the batch size worth gathering. The default answers them one by one with
    `infer`, and `max_batch = 1` tells the action server not to batch (it then calls `infer`
    directly, as without batching).
    """

    #: Requests worth answering in one `infer_batch` call; the action server's default batch size
    #: (`--max-batch 0`). 1: no batched path, so the server does not batch unless told to.
    max_batch: int = 1

    @abstractmethod
    def metadata(self) -> BackendMetadata: ...

    @abstractmethod
    def reset(self, episode_id: str, task_id: str, seed: int = 0) -> None: ...

    @abstractmethod
    def infer(self, obs: Observation) -> np.ndarray: ...

    def infer_batch(self, observations: Sequence[Observation]) -> list[np.ndarray | Exception]:
        """One entry per observation, in order: its actions (as `infer` returns them) or the
        exception it failed with (BackendError for an input refused), so one bad request fails
        alone. An episode's result must not depend on which other episodes share the call.
        Raises only when the whole call fails. Default: `infer` for each, one by one."""
        out: list[np.ndarray | Exception] = []
        for obs in observations:
            try:
                out.append(self.infer(obs))
            except Exception as exc:  # each request's failure is its own reply
                out.append(exc)
        return out

    def close(self) -> None:  # noqa: B027 - optional hook
        """Release resources; called once by the owner when done."""


T = TypeVar("T")


class EpisodeTable(Generic[T]):
    """Episodes started with `reset`, each with its task id and the caller's per-episode state.

    Bounded: the least recently used episode is forgotten first, so a long-running server does
    not grow without bound (there is no end-of-episode call); a forgotten episode is unknown
    again. Thread-safe.
    """

    def __init__(self, capacity: int = 4096) -> None:
        if capacity <= 0:
            raise ValueError(f"capacity must be positive, got {capacity}")
        self.capacity = capacity
        self._items: OrderedDict[str, tuple[str, T]] = OrderedDict()
        self._lock = threading.Lock()

    def start(self, episode_id: str, task_id: str, state: T = None) -> None:
        """Register (or restart) an episode with its task and state."""
        if not episode_id:
            raise BackendError("episode_id is empty")
        with self._lock:
            self._items[episode_id] = (task_id, state)
            self._items.move_to_end(episode_id)
            while len(self._items) > self.capacity:
                self._items.popitem(last=False)

    def task_of(self, episode_id: str) -> str | None:
        """The episode's task id (marking it recently used), or None for an unknown episode."""
        with self._lock:
            item = self._items.get(episode_id)
            if item is None:
                return None
            self._items.move_to_end(episode_id)
            return item[0]

    def get(self, episode_id: str, task_id: str = "") -> T:
        """The state of a started episode. Raises BackendError for an unknown episode, or when a
        non-empty `task_id` differs from the one given at reset (a client that switched tasks
        without a reset)."""
        with self._lock:
            item = self._items.get(episode_id)
            if item is not None:
                self._items.move_to_end(episode_id)
        if item is None:
            raise BackendError(f"unknown episode {episode_id!r}; call Reset before Infer")
        if task_id and task_id != item[0]:
            raise BackendError(
                f"observation.task_id {task_id!r} differs from {item[0]!r} given at Reset of {episode_id!r}"
            )
        return item[1]

    def __len__(self) -> int:
        with self._lock:
            return len(self._items)

"""The policy backend contract and the registry of backends by name.

A backend is the model behind an action server. It knows nothing about gRPC: it gets
domain Observations and returns action chunks as numpy arrays. Heavy backends register a
module path and are imported only when asked for (LeRobot-style lazy registry).
"""

from __future__ import annotations

import importlib
from abc import ABC, abstractmethod
from collections.abc import Callable

import numpy as np

from agentic_exec.contract import BackendMetadata
from agentic_exec.observation import Observation


class BackendError(ValueError):
    """A backend refuses an input (unknown task, unknown episode); the message says why."""


class PolicyBackend(ABC):
    """A frozen low-level policy.

    Contract: `reset(episode_id, task_id, seed)` starts or restarts an episode and must be
    called before `infer` sees that episode; `infer(obs)` returns float32 actions of shape
    [metadata.chunk_size, metadata.action_dim]. Implementations raise BackendError for an
    input they refuse. Calls for different episodes may arrive from several threads.
    """

    @abstractmethod
    def metadata(self) -> BackendMetadata: ...

    @abstractmethod
    def reset(self, episode_id: str, task_id: str, seed: int = 0) -> None: ...

    @abstractmethod
    def infer(self, obs: Observation) -> np.ndarray: ...

    def close(self) -> None:  # noqa: B027 - optional hook
        """Release resources; called once when the server stops."""


BackendFactory = Callable[..., PolicyBackend]

# name -> "module:attribute" (imported on first use) or a factory already imported.
_REGISTRY: dict[str, str | BackendFactory] = {
    "scripted": "services.backends.scripted.backend:ScriptedBackend",
    "constant": "services.backends.constant:ConstantBackend",
}


def register_backend(name: str, factory: str | BackendFactory) -> None:
    """Register a backend under `name`: a factory, or "module:attribute" imported lazily."""
    _REGISTRY[name] = factory


def known_backends() -> list[str]:
    return sorted(_REGISTRY)


def create_backend(name: str, **options) -> PolicyBackend:
    """Instantiate the backend registered as `name` with keyword options.

    An unknown name raises BackendError listing the known ones.
    """
    if name not in _REGISTRY:
        raise BackendError(f"unknown backend {name!r}; known backends: {', '.join(known_backends())}")
    factory = _REGISTRY[name]
    if isinstance(factory, str):
        module_name, _, attribute = factory.partition(":")
        factory = getattr(importlib.import_module(module_name), attribute)
        _REGISTRY[name] = factory
    return factory(**options)

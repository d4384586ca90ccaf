"""The registry of policy backends by name.

A backend (`agentic_exec.policy.PolicyBackend`, re-exported here) is the model behind an action
server. It knows nothing about gRPC: it gets domain Observations and returns action chunks as
numpy arrays. Heavy backends register a module path and are imported only when asked for
(LeRobot-style lazy registry).
"""

from __future__ import annotations

import importlib
from collections.abc import Callable

from agentic_exec.policy import BackendError, BackendMetadata, PolicyBackend

__all__ = [
    "BackendError",
    "BackendMetadata",
    "PolicyBackend",
    "check_backend",
    "create_backend",
    "known_backends",
    "register_backend",
]


BackendFactory = Callable[..., PolicyBackend]

# name -> "module:attribute" (imported on first use) or a factory already imported.
_REGISTRY: dict[str, str | BackendFactory] = {
    "scripted": "services.backends.scripted.backend:ScriptedBackend",
    "constant": "services.backends.constant:ConstantBackend",
    # A Diffusion Policy trained with `agentic-exec train-policy diffusion` (docs/diffusion_policy.md).
    "diffusion": "services.backends.diffusion.backend:DiffusionBackend",
    # Adapters for policy servers people already run (services.adapters): `serve --backend openpi`
    # re-exposes one as an ActionServer.
    "openpi": "services.adapters.openpi:OpenpiBackend",
    "openvla": "services.adapters.openvla:OpenVLABackend",
    "lerobot": "services.adapters.lerobot:LeRobotBackend",
}


def register_backend(name: str, factory: str | BackendFactory) -> None:
    """Register a backend under `name`: a factory, or "module:attribute" imported lazily."""
    _REGISTRY[name] = factory


def known_backends() -> list[str]:
    return sorted(_REGISTRY)


def check_backend(name: str) -> str:
    """`name` when it is registered; BackendError listing the known ones otherwise."""
    if name not in _REGISTRY:
        raise BackendError(f"unknown backend {name!r}; known backends: {', '.join(known_backends())}")
    return name


def create_backend(name: str, **options) -> PolicyBackend:
    """Instantiate the backend registered as `name` with keyword options.

    An unknown name raises BackendError listing the known ones.
    """
    factory = _REGISTRY[check_backend(name)]
    if isinstance(factory, str):
        module_name, _, attribute = factory.partition(":")
        factory = getattr(importlib.import_module(module_name), attribute)
        _REGISTRY[name] = factory
    return factory(**options)

"""The Observation domain object and its wire form (`agentic_exec.v1.Observation`).

The state layout is `agentic_exec.contract.STATE_LAYOUT` (re-exported here).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from agentic_exec.contract import STATE, STATE_DIM, STATE_LAYOUT, state_slices
from agentic_exec.tensor import TensorError, decode_tensor, encode_tensor
from agentic_exec.v1 import observation_pb2

__all__ = ["STATE_DIM", "STATE_LAYOUT", "Observation", "observation_from_proto", "observation_to_proto", "state_slices"]


@dataclass
class Observation:
    """One control step's observation, as a policy backend receives it."""

    state: np.ndarray
    instruction: str = ""
    task_id: str = ""
    episode_id: str = ""
    step: int = 0
    images: dict[str, np.ndarray] = field(default_factory=dict)
    privileged: dict[str, np.ndarray] = field(default_factory=dict)

    def part(self, name: str) -> np.ndarray:
        """A named slice of the state vector, e.g. obs.part("eef_pos")."""
        return self.state[STATE[name]]


def observation_to_proto(obs: Observation) -> observation_pb2.Observation:
    """Encode an Observation for the wire."""
    return observation_pb2.Observation(
        images={k: encode_tensor(v) for k, v in obs.images.items()},
        state=encode_tensor(np.asarray(obs.state, dtype=np.float32)),
        instruction=obs.instruction,
        task_id=obs.task_id,
        episode_id=obs.episode_id,
        step=obs.step,
        privileged={k: encode_tensor(np.asarray(v, dtype=np.float32)) for k, v in obs.privileged.items()},
    )


def observation_from_proto(
    message: observation_pb2.Observation,
    *,
    state_dim: int | None = STATE_DIM,
    cameras: dict[str, tuple[int, int]] | None = None,
) -> Observation:
    """Decode and validate an Observation; raises TensorError (a ValueError) on bad input.

    `cameras` maps each required camera to (height, width); missing ones are an error.
    """
    if not message.episode_id:
        raise TensorError("observation.episode_id is empty")
    if not message.HasField("state"):
        raise TensorError("observation.state is missing")
    if message.step < 0:
        raise TensorError(f"observation.step is {message.step}, must be >= 0")
    state = decode_tensor(message.state, name="observation.state", dtype=np.float32, shape=(state_dim,))
    if not np.all(np.isfinite(state)):
        raise TensorError("observation.state has non-finite entries")
    images = {}
    for name, (height, width) in (cameras or {}).items():
        if name not in message.images:
            raise TensorError(f"observation.images lacks camera {name!r} (has {sorted(message.images)})")
        images[name] = decode_tensor(
            message.images[name], name=f"observation.images[{name!r}]", dtype=np.uint8, shape=(height, width, 3)
        )
    privileged = {
        k: decode_tensor(v, name=f"observation.privileged[{k!r}]", dtype=np.float32)
        for k, v in message.privileged.items()
    }
    return Observation(
        state=state,
        instruction=message.instruction,
        task_id=message.task_id,
        episode_id=message.episode_id,
        step=message.step,
        images=images,
        privileged=privileged,
    )

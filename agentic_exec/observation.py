"""The Observation domain object and its wire form (`agentic_exec.v1.Observation`).

The state layout is `agentic_exec.contract.STATE_LAYOUT` (re-exported here).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field

import numpy as np

from agentic_exec.contract import STATE, STATE_DIM, STATE_LAYOUT, state_slices
from agentic_exec.privileged import PackedPrivileged, PrivilegedLayout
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
    privileged: Mapping[str, np.ndarray] = field(default_factory=dict)

    def part(self, name: str) -> np.ndarray:
        """A named slice of the state vector, e.g. obs.part("eef_pos")."""
        return self.state[STATE[name]]


def observation_to_proto(
    obs: Observation, into: observation_pb2.Observation | None = None
) -> observation_pb2.Observation:
    """Encode an Observation for the wire (into `into` when given, e.g. a request's field, so
    nothing is copied twice); the privileged state goes packed into one tensor with its layout
    (observation.proto: privileged_packed, privileged_layout, `agentic_exec.privileged`)."""
    message = observation_pb2.Observation() if into is None else into
    for name, image in obs.images.items():
        message.images[name].CopyFrom(encode_tensor(image))
    message.state.CopyFrom(encode_tensor(np.asarray(obs.state, dtype=np.float32)))
    message.instruction, message.task_id = obs.instruction, obs.task_id
    message.episode_id, message.step = obs.episode_id, obs.step
    if obs.privileged:
        packed = PackedPrivileged.of(obs.privileged)
        if packed is None:  # a name the layout string cannot carry: the map form
            for name, value in obs.privileged.items():
                message.privileged[name].CopyFrom(encode_tensor(np.asarray(value, dtype=np.float32)))
        else:
            message.privileged_packed.CopyFrom(encode_tensor(packed.flat))
            message.privileged_layout = packed.layout.text
    return message


def _privileged_from_proto(message: observation_pb2.Observation) -> Mapping[str, np.ndarray]:
    if not message.HasField("privileged_packed"):
        return {
            k: decode_tensor(v, name=f"observation.privileged[{k!r}]", dtype=np.float32)
            for k, v in message.privileged.items()
        }
    layout = PrivilegedLayout.parse(message.privileged_layout)
    flat = decode_tensor(
        message.privileged_packed, name="observation.privileged_packed", dtype=np.float32, shape=(layout.size,)
    )
    return PackedPrivileged(flat, layout)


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
    privileged = _privileged_from_proto(message)
    return Observation(
        state=state,
        instruction=message.instruction,
        task_id=message.task_id,
        episode_id=message.episode_id,
        step=message.step,
        images=images,
        privileged=privileged,
    )

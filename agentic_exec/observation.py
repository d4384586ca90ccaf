"""The Observation domain object and its wire form (`agentic_exec.v1.Observation`).

The state layout is `agentic_exec.contract.STATE_LAYOUT` (re-exported here).
"""

from __future__ import annotations

import functools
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
    """Encode an Observation for the wire; the privileged state goes packed into one tensor
    (observation.proto: privileged_packed, privileged_layout)."""
    message = observation_pb2.Observation(
        images={k: encode_tensor(v) for k, v in obs.images.items()},
        state=encode_tensor(np.asarray(obs.state, dtype=np.float32)),
        instruction=obs.instruction,
        task_id=obs.task_id,
        episode_id=obs.episode_id,
        step=obs.step,
    )
    if obs.privileged:
        values = [np.asarray(v, dtype=np.float32) for v in obs.privileged.values()]
        layout = _layout_string(tuple((k, v.shape) for k, v in zip(obs.privileged, values, strict=True)))
        if layout is None:  # a name the layout string cannot carry: the map form
            for k, v in zip(obs.privileged, values, strict=True):
                message.privileged[k].CopyFrom(encode_tensor(v))
        else:
            message.privileged_packed.CopyFrom(encode_tensor(np.concatenate([v.ravel() for v in values])))
            message.privileged_layout = layout
    return message


@functools.lru_cache(maxsize=64)
def _layout_string(entries: tuple[tuple[str, tuple[int, ...]], ...]) -> str | None:
    """ "name:3;other:4x1;scalar:" for the entries, or None when a name holds ":" or ";"."""
    if any(":" in name or ";" in name for name, _ in entries):
        return None
    return ";".join(f"{name}:{'x'.join(map(str, shape))}" for name, shape in entries)


@functools.lru_cache(maxsize=64)
def parse_privileged_layout(layout: str) -> tuple[tuple[str, tuple[int, ...], int, int], ...]:
    """(name, shape, offset, size) of every entry of a privileged_layout string; TensorError
    when it is malformed. Cached: one episode sends the same string at every step."""
    entries, offset = [], 0
    for item in layout.split(";") if layout else []:
        name, sep, dims = item.rpartition(":")
        try:
            shape = tuple(int(d) for d in dims.split("x")) if dims else ()
        except ValueError:
            shape = None
        if not sep or not name or shape is None or any(d < 0 for d in shape):
            raise TensorError(f"observation.privileged_layout entry {item!r} is not NAME:DIMS")
        size = int(np.prod(shape, dtype=np.int64))
        entries.append((name, shape, offset, size))
        offset += size
    return tuple(entries)


def _privileged_from_proto(message: observation_pb2.Observation) -> dict[str, np.ndarray]:
    if not message.HasField("privileged_packed"):
        return {
            k: decode_tensor(v, name=f"observation.privileged[{k!r}]", dtype=np.float32)
            for k, v in message.privileged.items()
        }
    layout = parse_privileged_layout(message.privileged_layout)
    total = sum(entry[3] for entry in layout)
    flat = decode_tensor(
        message.privileged_packed, name="observation.privileged_packed", dtype=np.float32, shape=(total,)
    )
    return {name: flat[offset : offset + size].reshape(shape) for name, shape, offset, size in layout}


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

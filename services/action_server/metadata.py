"""BackendMetadata <-> `agentic_exec.v1.PolicyMetadata`: what a policy needs and produces."""

from __future__ import annotations

from agentic_exec.contract import BackendMetadata
from agentic_exec.v1 import action_server_pb2


def metadata_to_proto(meta: BackendMetadata) -> action_server_pb2.PolicyMetadata:
    """BackendMetadata -> PolicyMetadata, state layout with explicit start indices."""
    layout, start = [], 0
    for name, size in meta.state_layout:
        layout.append(action_server_pb2.StateField(name=name, start=start, size=size))
        start += size
    return action_server_pb2.PolicyMetadata(
        action_dim=meta.action_dim,
        chunk_size=meta.chunk_size,
        cameras=[action_server_pb2.CameraSpec(name=n, height=h, width=w) for n, (h, w) in meta.cameras.items()],
        state_layout=layout,
        backend=meta.backend,
        version=meta.version,
        requires_privileged_state=meta.requires_privileged_state,
        description=meta.description,
        settings=dict(meta.settings),
    )


def metadata_from_proto(message: action_server_pb2.PolicyMetadata) -> BackendMetadata:
    """BackendMetadata from an `agentic_exec.v1.PolicyMetadata` message."""
    return BackendMetadata(
        backend=message.backend,
        version=message.version,
        action_dim=message.action_dim,
        chunk_size=message.chunk_size,
        cameras={c.name: (c.height, c.width) for c in message.cameras},
        state_layout=tuple((f.name, f.size) for f in message.state_layout),
        requires_privileged_state=message.requires_privileged_state,
        description=message.description,
        settings=dict(message.settings),
    )

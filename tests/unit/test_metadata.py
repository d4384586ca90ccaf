from services.action_server.backend import BackendMetadata
from services.action_server.metadata import metadata_from_proto, metadata_to_proto


def test_metadata_round_trip_keeps_every_field():
    meta = BackendMetadata(
        backend="x",
        version="3",
        action_dim=7,
        chunk_size=8,
        cameras={"agentview": (256, 256), "wrist": (128, 96)},
        requires_privileged_state=True,
        description="d",
        settings={"noise": "0.5"},
    )
    message = metadata_to_proto(meta)
    assert [(f.name, f.start, f.size) for f in message.state_layout][:2] == [("eef_pos", 0, 3), ("eef_quat_xyzw", 3, 4)]
    assert metadata_from_proto(message) == meta

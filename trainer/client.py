"""A small client of the trainer (status for progress bars and tests, episode submission)."""

from __future__ import annotations

import os
from pathlib import Path

from agentic_exec.v1 import trainer_pb2, trainer_pb2_grpc
from services.grpc_serving import channel_options, open_channel


class TrainerClient:
    def __init__(self, target: str, timeout_s: float = 10.0):
        self.target, self.timeout_s = target, timeout_s
        self._channel = open_channel(target, channel_options())
        self.stub = trainer_pb2_grpc.TrainerStub(self._channel)

    def status(self) -> trainer_pb2.TrainerStatus:
        return self.stub.GetStatus(trainer_pb2.GetStatusRequest(), timeout=self.timeout_s, wait_for_ready=True)

    def submit(self, episode: trainer_pb2.TrainingEpisode) -> trainer_pb2.SubmitReply:
        return self.stub.SubmitEpisode(episode, timeout=self.timeout_s, wait_for_ready=True)

    def current_policy(self) -> trainer_pb2.PolicyUpdate:
        """The policy the trainer publishes now (the first message of a WatchPolicy stream)."""
        call = self.stub.WatchPolicy(
            trainer_pb2.WatchPolicyRequest(have_generation=0, have_version=-1),
            timeout=self.timeout_s,
            wait_for_ready=True,
        )
        try:
            return next(iter(call))
        finally:
            call.cancel()

    def save_current_policy(self, path: Path) -> Path:
        """Write the current policy's checkpoint file to `path` (atomic); returns the path."""
        data = self.current_policy().checkpoint
        tmp = path.with_name(f".{path.name}.tmp")
        tmp.write_bytes(data)
        os.replace(tmp, path)
        return path

    def current_policy_meta(self):
        """The CheckpointMeta of the current policy (its network sizes, version, generation)."""
        import tempfile

        from agentic_exec.method.network import load_checkpoint

        with tempfile.TemporaryDirectory() as tmp:
            return load_checkpoint(self.save_current_policy(Path(tmp) / "policy.safetensors"))[1]

    def close(self) -> None:
        self._channel.close()

    def __enter__(self) -> TrainerClient:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

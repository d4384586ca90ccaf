"""A small client of the trainer (status for progress bars and tests, episode submission)."""

from __future__ import annotations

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

    def close(self) -> None:
        self._channel.close()

    def __enter__(self) -> TrainerClient:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

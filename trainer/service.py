"""TrainerServicer: the `agentic_exec.v1.Trainer` rpcs over an EpisodeIntake and a Learner, and
the update thread that turns accepted episodes into new policy versions.

The current policy is kept as checkpoint bytes with its (generation, version); WatchPolicy
streams send it to every watcher that has something older, and every newer one as it is
published. A restarted trainer publishes its resumed policy before it accepts any episode.
"""

from __future__ import annotations

import logging
import tempfile
import threading
from pathlib import Path

import grpc

from agentic_exec.v1 import trainer_pb2, trainer_pb2_grpc
from trainer.intake import EpisodeIntake, EpisodeRefused
from trainer.learner import Learner

log = logging.getLogger(__name__)

SERVICE_NAME = trainer_pb2.DESCRIPTOR.services_by_name["Trainer"].full_name


class TrainerCore:
    """Learner + intake + publication, shared by the servicer and the update thread."""

    def __init__(self, learner: Learner, intake: EpisodeIntake):
        self.learner, self.intake = learner, intake
        self._scratch = Path(tempfile.mkdtemp(prefix="agentic-exec-trainer-"))
        self._published = threading.Condition()
        self._policy: tuple[int, int, bytes] = (0, -1, b"")
        self._stopping = threading.Event()
        self._wake = threading.Event()
        self.ready = False
        self.last_metrics: dict[str, float] = {}
        self.updates_failed = 0

    def publish(self) -> None:
        data = self.learner.policy_bytes(self._scratch)
        with self._published:
            self._policy = (self.learner.generation, self.learner.version, data)
            self._published.notify_all()
        log.info("published policy generation %d version %d", self.learner.generation, self.learner.version)

    def current(self) -> tuple[int, int, bytes]:
        with self._published:
            return self._policy

    def wait_newer(self, have: tuple[int, int], timeout: float) -> tuple[int, int, bytes] | None:
        with self._published:
            self._published.wait_for(lambda: self._policy[:2] > have or self._stopping.is_set(), timeout=timeout)
            return self._policy if self._policy[:2] > have else None

    def step(self) -> bool:
        """One update if enough decisions wait; returns whether one ran."""
        cfg = self.learner.cfg
        episodes = self.intake.take(cfg.batch_decisions)
        if episodes is None:
            return False
        version = self.learner.version
        lag = [version - int(v) for e in episodes for v in e.versions]
        metrics = self.learner.update(episodes, lag)
        self.learner.save(self.intake.dropped, self.intake.consumed)
        self.publish()
        self.intake.drop_stale(self.learner.version)
        self.learner.log(metrics, self.intake.dropped)
        self.last_metrics = metrics
        return True

    def run_updates(self) -> None:
        while not self._stopping.is_set():
            self._wake.wait(0.5)
            self._wake.clear()
            try:
                while self.step():
                    pass
            except Exception:
                self.updates_failed += 1
                log.exception("PPO update failed; its episodes are dropped")

    @property
    def stopping(self) -> bool:
        return self._stopping.is_set()

    def wake(self) -> None:
        self._wake.set()

    def stop(self) -> None:
        self._stopping.set()
        self._wake.set()
        with self._published:
            self._published.notify_all()


class TrainerServicer(trainer_pb2_grpc.TrainerServicer):
    def __init__(self, core: TrainerCore):
        self.core = core

    def SubmitEpisode(self, request: trainer_pb2.TrainingEpisode, context: grpc.ServicerContext):
        learner = self.core.learner
        reply = trainer_pb2.SubmitReply(policy_version=learner.version, generation=learner.generation)
        if not self.core.ready:
            reply.reason = "not_ready"
            return reply
        try:
            self.core.intake.submit(request, learner.generation, learner.version)
        except EpisodeRefused as exc:
            log.info("episode %.100r refused: %s", request.episode_id, exc)
            if exc.reason == "malformed":  # input no honest supervisor sends: a protocol error, not a reply
                context.abort(grpc.StatusCode.INVALID_ARGUMENT, str(exc)[:1000])
            reply.reason = exc.reason
            return reply
        reply.accepted, reply.reason = True, "ok"
        self.core.wake()
        return reply

    def WatchPolicy(self, request: trainer_pb2.WatchPolicyRequest, context: grpc.ServicerContext):
        have = (request.have_generation, request.have_version)
        while context.is_active() and not self.core.stopping:
            newer = self.core.wait_newer(have, timeout=1.0)
            if newer is None:
                continue
            generation, version, data = newer
            have = (generation, version)
            yield trainer_pb2.PolicyUpdate(generation=generation, policy_version=version, checkpoint=data)

    def GetStatus(self, request: trainer_pb2.GetStatusRequest, context: grpc.ServicerContext):
        learner, intake = self.core.learner, self.core.intake
        return trainer_pb2.TrainerStatus(
            generation=learner.generation,
            policy_version=learner.version,
            decisions=learner.state.decisions,
            episodes=learner.state.episodes,
            dropped=dict(intake.dropped),
            pending_decisions=intake.pending_decisions(),
        )

"""Start and run the trainer: settings, bound server, health, reflection, graceful stop.

`start_trainer(settings)` resumes from the newest checkpoint in settings.checkpoint_dir (or
starts fresh), publishes the policy, and only then accepts episodes; it returns a
RunningTrainer with the port bound (tests pass port 0). `serve(settings)` blocks until SIGTERM /
SIGINT.
"""

from __future__ import annotations

import logging
import threading
from dataclasses import dataclass, field

import grpc
from grpc_health.v1 import health

from agentic_exec.v1 import trainer_pb2_grpc
from services.grpc_serving import (
    GrpcSecurity,
    add_standard_services,
    bind,
    format_address,
    new_server,
    run_until_signal,
)
from trainer.intake import EpisodeIntake
from trainer.learner import Learner
from trainer.service import SERVICE_NAME, TrainerCore, TrainerServicer
from trainer.settings import TrainerSettings

log = logging.getLogger(__name__)


@dataclass
class RunningTrainer:
    server: grpc.Server
    port: int
    settings: TrainerSettings
    core: TrainerCore
    health: health.HealthServicer
    thread: threading.Thread
    #: TLS and token of the server; `security.refused()` counts the calls refused for their token.
    security: GrpcSecurity | None = None
    _stopped: bool = field(default=False, repr=False)

    @property
    def address(self) -> str:
        return format_address(self.settings.host, self.port)

    def stop(self, grace_s: float | None = None) -> None:
        if self._stopped:
            return
        self._stopped = True
        self.health.enter_graceful_shutdown()
        self.core.stop()
        self.server.stop(self.settings.grace_s if grace_s is None else grace_s).wait()
        self.thread.join(timeout=30)
        self.core.learner.close()
        log.info("trainer on %s stopped", self.address)


def start_trainer(settings: TrainerSettings) -> RunningTrainer:
    """Build the learner (resuming when a checkpoint exists), publish, bind and start. ValueError
    when it would bind beyond loopback without a credential (`TlsServerSettings.grpc_security`)."""
    security = settings.grpc_security()  # before anything starts: a refusal leaves nothing behind
    import torch

    torch.set_num_threads(1)  # batch-sized MLPs: threads only fight the simulation workers
    learner = Learner(settings)
    intake = EpisodeIntake(
        learner.network.config.obs_dim,
        settings.privileged_dim,
        learner.rewards,
        settings.timeout,
        settings.max_lag,
        learner.state.consumed,
        task_id=settings.task_id,
        max_decisions=settings.max_episode_decisions,
    )
    intake.dropped.update({k: v for k, v in learner.state.dropped.items() if k in intake.dropped})
    core = TrainerCore(learner, intake)
    core.publish()  # before any episode is accepted: supervisors must act with this generation
    server = new_server(settings.max_workers, settings.max_message_bytes, security)
    trainer_pb2_grpc.add_TrainerServicer_to_server(TrainerServicer(core), server)
    health_servicer = add_standard_services(server, SERVICE_NAME)
    port = bind(server, settings.host, settings.port, security.credentials)
    server.start()
    core.ready = True
    thread = threading.Thread(target=core.run_updates, name="trainer-updates", daemon=True)
    thread.start()
    running = RunningTrainer(server, port, settings, core, health_servicer, thread, security)
    log.info(
        "trainer listening on %s (generation %d, version %d%s)",
        running.address,
        learner.generation,
        learner.version,
        f", resumed from {learner.resumed_from}" if learner.resumed_from else "",
    )
    return running


def serve(settings: TrainerSettings) -> int:
    running = start_trainer(settings)
    return run_until_signal(running.stop, settings.grace_s)

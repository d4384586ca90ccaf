"""The supervisor's link to the trainer: finished training episodes out, new policy versions in.

Why the supervisor sends episodes, not the worker: it holds the exact actor observation, log-prob,
value and policy version of every decision (the worker would have to echo them back), it sees
the final actor observation the trainer bootstraps a truncated episode from, and there are far
fewer supervisors than workers, so the trainer keeps few connections. A worker that dies
mid-episode leaves a cancelled session, which is never sent: an episode reaches the trainer
whole or not at all. Each episode carries (worker id, sequence number) from EpisodeStart so the
trainer counts it once even when a submission is retried. An episode says what happened (the
modes chosen, why it ended, whether it succeeded) and no rewards: the trainer computes those with
its own settings (trainer/intake.py), which alone decide, for instance, how a timeout counts.

New versions arrive by a `WatchPolicy` stream (pull), reconnected with backoff when the trainer
restarts; the holder swaps only to a strictly newer (generation, version).
"""

from __future__ import annotations

import logging
import queue
import tempfile
import threading
import time
from pathlib import Path

import grpc
import numpy as np

from agentic_exec.contract import EndReason
from agentic_exec.method.policies import LearnedPolicy, PolicyHolder
from agentic_exec.method.session import SupervisionSession
from agentic_exec.tensor import encode_tensor
from agentic_exec.v1 import trainer_pb2, trainer_pb2_grpc
from services.grpc_serving import channel_options, open_channel

log = logging.getLogger(__name__)


def training_episode(session: SupervisionSession) -> trainer_pb2.TrainingEpisode | None:
    """The TrainingEpisode message of a finished explore session; None when it has no decision
    or did not end as an episode does (`EndReason`: a broken stream, say)."""
    decisions = list(session.training_decisions)
    if session.reason not in tuple(EndReason) or not decisions:
        return None
    message = trainer_pb2.TrainingEpisode(
        worker_id=session.info.worker_id,
        sequence=session.info.sequence,
        episode_id=session.episode_id,
        task_id=session.info.task_id,
        success=bool(session.success),
        reason=session.reason,
        final_observation=encode_tensor(session.observation().astype(np.float32)),
        steps=session.steps,
        recovery_steps=session.recovery_steps,
    )
    if session.last_privileged is not None:
        message.final_privileged.CopyFrom(encode_tensor(np.asarray(session.last_privileged, dtype=np.float32)))
    for d in decisions:
        row = message.decisions.add(
            nominal_step=d.nominal_step,
            actor_observation=encode_tensor(d.actor_obs.astype(np.float32)),
            mode=int(d.mode),
            log_prob=d.log_prob,
            value=d.value,
            policy_version=d.policy_version,
            generation=d.generation,
        )
        if d.privileged is not None:
            row.privileged.CopyFrom(encode_tensor(np.asarray(d.privileged, dtype=np.float32)))
    return message


class TrainerLink:
    """Sends finished training sessions to the trainer at `target` (a queue and a sender thread,
    retrying while the trainer is unreachable for up to `retry_s`) and keeps `holder` on the
    trainer's newest policy (a watcher thread). `submit` never blocks the caller."""

    def __init__(
        self,
        target: str,
        holder: PolicyHolder,
        *,
        timeout_s: float = 10.0,
        retry_s: float = 60.0,
        max_queue: int = 10_000,
        expect: dict | None = None,
    ):
        self.target, self.holder = target, holder
        self.timeout_s, self.retry_s, self.expect = timeout_s, retry_s, expect or {}
        self._channel = open_channel(target, channel_options())
        self._stub = trainer_pb2_grpc.TrainerStub(self._channel)
        self._queue: queue.Queue = queue.Queue(maxsize=max_queue)
        self._stop = threading.Event()
        #: Set once the holder runs a policy the trainer published (sessions before that would
        #: decide with a policy the trainer refuses as another generation).
        self.first_policy = threading.Event()
        self.sent = 0
        self.refused: dict[str, int] = {}
        self.lost = 0
        self._sender = threading.Thread(target=self._send_loop, name="trainer-sender", daemon=True)
        self._watcher = threading.Thread(target=self._watch_loop, name="trainer-watcher", daemon=True)
        self._sender.start()
        self._watcher.start()

    def submit(self, session: SupervisionSession) -> None:
        message = training_episode(session)
        if message is None:
            return
        try:
            self._queue.put_nowait(message)
        except queue.Full:
            self.lost += 1
            log.warning("trainer queue full; episode %s dropped", session.episode_id)

    def _send_loop(self) -> None:
        while not self._stop.is_set():
            try:
                message = self._queue.get(timeout=0.2)
            except queue.Empty:
                continue
            deadline, delay = time.monotonic() + self.retry_s, 0.1
            while not self._stop.is_set():
                try:
                    reply = self._stub.SubmitEpisode(message, timeout=self.timeout_s, wait_for_ready=True)
                except grpc.RpcError as exc:
                    retriable = exc.code() in (grpc.StatusCode.UNAVAILABLE, grpc.StatusCode.DEADLINE_EXCEEDED)
                    if retriable and time.monotonic() < deadline:
                        time.sleep(delay)
                        delay = min(delay * 2, 2.0)
                        continue
                    if exc.code() == grpc.StatusCode.INVALID_ARGUMENT:  # the trainer's "malformed"
                        self.refused["malformed"] = self.refused.get("malformed", 0) + 1
                        log.warning("trainer refused episode %s as malformed: %s", message.episode_id, exc.details())
                        break
                    self.lost += 1
                    log.error("episode %s not delivered: %s: %s", message.episode_id, exc.code().name, exc.details())
                    break
                if reply.accepted:
                    self.sent += 1
                else:
                    self.refused[reply.reason] = self.refused.get(reply.reason, 0) + 1
                    log.info("trainer refused episode %s: %s", message.episode_id, reply.reason)
                break

    def _watch_loop(self) -> None:
        delay = 0.1
        while not self._stop.is_set():
            policy, _ = self.holder.current()
            have = (policy.generation, policy.version)
            request = trainer_pb2.WatchPolicyRequest(have_generation=have[0], have_version=have[1])
            try:
                self._call = self._stub.WatchPolicy(request, wait_for_ready=True)
                for update in self._call:
                    delay = 0.1
                    self._apply(update)
            except grpc.RpcError as exc:
                if self._stop.is_set() or exc.code() == grpc.StatusCode.CANCELLED:
                    return
                log.debug("policy watch: %s; reconnecting", exc.code().name)
            self._stop.wait(delay)
            delay = min(delay * 2, 2.0)

    def _apply(self, update: trainer_pb2.PolicyUpdate) -> None:
        with tempfile.TemporaryDirectory() as tmp:
            path = Path(tmp) / "policy.safetensors"
            path.write_bytes(update.checkpoint)
            try:
                policy = LearnedPolicy.load_checkpoint(path, **self.expect)
            except Exception as exc:  # a broken update must not take the supervisor down
                log.error("policy update %d/%d unusable: %s", update.generation, update.policy_version, exc)
                return
        policy.source = f"trainer {self.target}"
        if self.holder.set_if_newer(policy):
            log.info("policy from trainer: generation %d version %d", update.generation, update.policy_version)
        self.first_policy.set()

    def wait_first_policy(self, timeout_s: float) -> bool:
        return self.first_policy.wait(timeout_s)

    def close(self) -> None:
        self._stop.set()
        call = getattr(self, "_call", None)
        if call is not None:
            call.cancel()
        self._sender.join(timeout=2)
        self._channel.close()

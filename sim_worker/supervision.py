"""The worker's side of supervision: one Supervise stream per episode, and the rollback that
carries out a RETRY or REPAIR directive.

The worker streams a StepRecord for every control step without waiting; only after every
K-th nominal step does it block for the Directive the supervisor owes it, so there is one
round trip per decision, not per step.
"""

from __future__ import annotations

import queue
import threading
from dataclasses import dataclass

import grpc
import numpy as np

from agentic_exec.contract import ExecutionMode, Pose
from agentic_exec.tensor import decode_tensor, encode_tensor
from agentic_exec.v1 import supervisor_pb2, supervisor_pb2_grpc

_END = object()


class SupervisorError(RuntimeError):
    """The supervisor stream failed or broke the protocol."""


@dataclass(frozen=True)
class Directive:
    """A decision as the worker carries it out."""

    nominal_step: int
    step: int
    mode: ExecutionMode
    target: Pose | None
    q_local: float
    q_global: float
    policy_version: int


def directive_from_proto(message: supervisor_pb2.Directive) -> Directive:
    target = None
    if message.mode in (supervisor_pb2.RETRY, supervisor_pb2.REPAIR):
        pos = decode_tensor(message.target_pos, name="directive.target_pos", dtype=np.float32, shape=(3,))
        quat = decode_tensor(message.target_quat, name="directive.target_quat", dtype=np.float32, shape=(4,))
        target = Pose.of(pos, quat)
    return Directive(
        message.nominal_step,
        message.step,
        ExecutionMode(message.mode),
        target,
        message.q_local,
        message.q_global,
        message.policy_version,
    )


class SupervisorLink:
    """A connection to a supervisor; `open(...)` starts one episode's stream."""

    def __init__(self, target: str, timeout_s: float = 10.0):
        self.target, self.timeout_s = target, timeout_s
        self._channel = grpc.insecure_channel(target)
        self._stub = supervisor_pb2_grpc.SupervisorStub(self._channel)
        try:
            self.config = self._stub.GetConfig(
                supervisor_pb2.GetConfigRequest(), timeout=timeout_s, wait_for_ready=True
            )
        except grpc.RpcError as exc:
            raise SupervisorError(f"supervisor {target}: {exc.code().name}: {exc.details()}") from exc

    @property
    def decision_interval(self) -> int:
        return self.config.decision_interval

    def open(self, episode_id: str, task_id: str, low_level_policy: str, seed: int, explore: bool = False):
        return EpisodeStream(self, episode_id, task_id, low_level_policy, seed, explore)

    def close(self) -> None:
        self._channel.close()


class EpisodeStream:
    """One episode's Supervise stream. `step(...)` returns the Directive at decision steps."""

    def __init__(self, link: SupervisorLink, episode_id, task_id, low_level_policy, seed, explore):
        self.link = link
        self.interval = link.decision_interval
        self.nominal = 0
        self._requests: queue.SimpleQueue = queue.SimpleQueue()
        self._replies: queue.SimpleQueue = queue.SimpleQueue()
        self._call = link._stub.Supervise(iter(self._requests.get, _END))
        self._reader = threading.Thread(target=self._read, name="supervise-reader", daemon=True)
        self._reader.start()
        start = supervisor_pb2.EpisodeStart(
            episode_id=episode_id, task_id=task_id, low_level_policy=low_level_policy, explore=explore, seed=seed
        )
        self._requests.put(supervisor_pb2.WorkerMessage(start=start))
        self._closed = False

    def _read(self) -> None:
        try:
            for reply in self._call:
                self._replies.put(reply)
        except grpc.RpcError as exc:
            self._replies.put(exc)
        self._replies.put(_END)

    def step(self, step: int, proprio, action, contact: bool, recovery: bool) -> Directive | None:
        """Send one step; after every K-th nominal step, wait for and return its Directive."""
        record = supervisor_pb2.StepRecord(
            step=step,
            proprio=encode_tensor(np.asarray(proprio, dtype=np.float32)),
            action=encode_tensor(np.clip(np.asarray(action, dtype=np.float32), -1.0, 1.0)),
            contact=bool(contact),
            recovery=bool(recovery),
        )
        self._requests.put(supervisor_pb2.WorkerMessage(step=record))
        if recovery:
            return None
        self.nominal += 1
        if self.nominal % self.interval:
            return None
        try:
            reply = self._replies.get(timeout=self.link.timeout_s)
        except queue.Empty:
            self.cancel()
            wait = self.link.timeout_s
            raise SupervisorError(f"no directive for nominal step {self.nominal} within {wait} s") from None
        if reply is _END:
            raise SupervisorError("supervisor ended the stream")
        if isinstance(reply, grpc.RpcError):
            raise SupervisorError(f"supervisor: {reply.code().name}: {reply.details()}")
        if reply.nominal_step != self.nominal:
            self.cancel()
            raise SupervisorError(f"directive for nominal step {reply.nominal_step}, expected {self.nominal}")
        return directive_from_proto(reply)

    def end(self, success: bool, reason: str) -> None:
        """Report the outcome and half-close the stream."""
        if self._closed:
            return
        self._requests.put(supervisor_pb2.WorkerMessage(end=supervisor_pb2.EpisodeEnd(success=success, reason=reason)))
        self._closed = True
        self._requests.put(_END)
        self._reader.join(timeout=self.link.timeout_s)

    def cancel(self) -> None:
        self._closed = True
        self._call.cancel()

"""The worker's side of supervision: one Supervise stream per episode, and the rollback that
carries out a RETRY or REPAIR directive.

The worker records every control step and sends the records of a decision interval together,
in one StepRecords message with the K-th nominal step that ends it; only then does it block for
the Directive the supervisor owes it. So there is one message and one round trip per decision,
not per step (fewer messages and thread wake-ups in both processes). Recovery steps wait for
the next decision step, or the episode's end, so the supervisor's view of the episode (the live
page included) lags by up to one interval, and through a rollback by the rollback as well.
"""

from __future__ import annotations

import itertools
import os
import queue
import secrets
import socket
import time
from dataclasses import asdict, dataclass

import grpc
import numpy as np

from agentic_exec.contract import ExecutionMode, OracleFacts, Pose
from agentic_exec.tensor import decode_tensor, encode_tensor
from agentic_exec.v1 import supervisor_pb2, supervisor_pb2_grpc
from services.grpc_serving import DEFAULT_MAX_MESSAGE_BYTES, channel_options, open_channel
from services.grpc_streams import BidiStream, StreamEnded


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
    generation: int = 0
    #: Gripper command to hold during the rollback; None: RollbackConfig.gripper (open).
    gripper: float | None = None
    #: Joint posture float [7] to return to during the rollback; None: the end-effector pose only.
    joints: np.ndarray | None = None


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
        message.generation,
        _gripper(message) if message.HasField("target_gripper") else None,
        _joints(message) if message.HasField("target_joints") else None,
    )


def _gripper(message: supervisor_pb2.Directive) -> float:
    value = float(message.target_gripper)
    if not -1.0 <= value <= 1.0:  # NaN fails this too
        raise SupervisorError(f"directive.target_gripper is {value}, outside [-1, 1]")
    return value


def _joints(message: supervisor_pb2.Directive) -> np.ndarray:
    joints = decode_tensor(message.target_joints, name="directive.target_joints", dtype=np.float32, shape=(7,))
    if not np.all(np.isfinite(joints)):
        raise SupervisorError(f"directive.target_joints has non-finite values: {joints.tolist()}")
    return joints.astype(np.float64)


class SupervisorLink:
    """A connection to a supervisor at `target`; `open(...)` starts one episode's stream.

    Like the action server's client: messages up to `max_message_bytes`, quick reconnects, and
    a wait of up to `ready_timeout_s` (default 3 x timeout_s) for the supervisor to answer
    GetConfig, retried while it is UNAVAILABLE. `worker_id` names this worker process to the
    trainer (default: host name, process id and a random suffix, unique per process);
    every opened episode gets the next sequence number."""

    def __init__(
        self,
        target: str,
        timeout_s: float = 10.0,
        *,
        worker_id: str | None = None,
        ready_timeout_s: float | None = None,
        max_message_bytes: int = DEFAULT_MAX_MESSAGE_BYTES,
    ):
        self.target, self.timeout_s = target, timeout_s
        self.worker_id = worker_id or default_worker_id()
        self._sequence = itertools.count()
        self._channel = open_channel(target, channel_options(max_message_bytes))
        self._stub = supervisor_pb2_grpc.SupervisorStub(self._channel)
        try:
            self.wait_ready(3 * timeout_s if ready_timeout_s is None else ready_timeout_s)
        except SupervisorError:
            self._channel.close()
            raise

    def wait_ready(self, timeout_s: float) -> None:
        """Wait up to `timeout_s` for the supervisor to answer GetConfig (retried while it is
        UNAVAILABLE, e.g. restarting) and keep its config; SupervisorError when it does not."""
        deadline = time.monotonic() + timeout_s
        while True:
            try:
                self.config = self._stub.GetConfig(
                    supervisor_pb2.GetConfigRequest(),
                    timeout=max(deadline - time.monotonic(), 0.1),
                    wait_for_ready=True,
                )
                return
            except grpc.RpcError as exc:
                if exc.code() not in _RETRIABLE or time.monotonic() >= deadline:
                    raise SupervisorError(f"supervisor {self.target}: {exc.code().name}: {exc.details()}") from exc
                time.sleep(0.1)

    @property
    def decision_interval(self) -> int:
        return self.config.decision_interval

    def open(self, episode_id: str, task_id: str, low_level_policy: str, seed: int, explore: bool = False):
        return EpisodeStream(self, episode_id, task_id, low_level_policy, seed, explore, next(self._sequence))

    def close(self) -> None:
        self._channel.close()


_RETRIABLE = (grpc.StatusCode.UNAVAILABLE, grpc.StatusCode.DEADLINE_EXCEEDED)


def reported_action(action) -> np.ndarray:
    """The action of a step as the supervisor sees it: float32, clipped to the action space
    [-1, 1] (a disturbance's U(-3, 3) is clipped there by the controller too)."""
    return np.clip(np.asarray(action, dtype=np.float32), -1.0, 1.0)


def default_worker_id() -> str:
    """host-pid-random: unique per worker process, also among identical scaled containers."""
    return f"{socket.gethostname()}-{os.getpid()}-{secrets.token_hex(3)}"


class EpisodeStream:
    """One episode's Supervise stream. `step(...)` returns the Directive at decision steps."""

    def __init__(self, link: SupervisorLink, episode_id, task_id, low_level_policy, seed, explore, sequence=0):
        self.link = link
        self.interval = link.decision_interval
        #: The supervisor's policy reads OracleFacts (the oracle): send them with nominal steps.
        self.oracle_facts = bool(link.config.oracle_facts)
        self.nominal = 0
        self._stream = BidiStream(link._stub.Supervise, name="supervise-reader")
        start = supervisor_pb2.EpisodeStart(
            episode_id=episode_id,
            task_id=task_id,
            low_level_policy=low_level_policy,
            explore=explore,
            seed=seed,
            worker_id=link.worker_id,
            sequence=sequence,
        )
        self._stream.send(supervisor_pb2.WorkerMessage(start=start))
        self._closed = False
        self._pending: list[supervisor_pb2.StepRecord] = []

    def _flush(self) -> None:
        """Send the records held since the last decision, in one message."""
        if len(self._pending) == 1:
            self._stream.send(supervisor_pb2.WorkerMessage(step=self._pending[0]))
        elif self._pending:
            self._stream.send(supervisor_pb2.WorkerMessage(steps=supervisor_pb2.StepRecords(records=self._pending)))
        self._pending = []

    def step(
        self,
        step: int,
        proprio,
        action,
        contact: bool,
        recovery: bool,
        privileged=None,
        oracle: OracleFacts | None = None,
        pushed: bool = False,
    ) -> Directive | None:
        """Record one step; after every K-th nominal step, send the records held since the last
        decision and wait for and return its Directive.
        `privileged` (the critic's vector, training only) is sent with nominal steps that end a
        decision interval and, as the final state, with every step (the supervisor keeps the last).
        `oracle` (the oracle supervisor's facts, a diagnostic) goes with the record when given.
        `pushed`: the disturbance replaced the policy's action at this step."""
        record = supervisor_pb2.StepRecord(
            step=step,
            proprio=encode_tensor(np.asarray(proprio, dtype=np.float32)),
            action=encode_tensor(reported_action(action)),
            contact=bool(contact),
            recovery=bool(recovery),
            pushed=bool(pushed),
        )
        if privileged is not None:
            record.privileged.CopyFrom(encode_tensor(np.asarray(privileged, dtype=np.float32)))
        if oracle is not None:
            record.oracle.CopyFrom(supervisor_pb2.OracleFacts(**asdict(oracle)))
        self._pending.append(record)
        if recovery:
            return None
        self.nominal += 1
        if self.nominal % self.interval:
            return None
        self._flush()
        try:
            reply = self._stream.receive(timeout=self.link.timeout_s)
        except queue.Empty:
            self.cancel()
            wait = self.link.timeout_s
            raise SupervisorError(f"no directive for nominal step {self.nominal} within {wait} s") from None
        except StreamEnded:
            raise SupervisorError("supervisor ended the stream") from None
        except grpc.RpcError as exc:
            raise SupervisorError(f"supervisor: {exc.code().name}: {exc.details()}") from None
        if reply.nominal_step != self.nominal:
            self.cancel()
            raise SupervisorError(f"directive for nominal step {reply.nominal_step}, expected {self.nominal}")
        return directive_from_proto(reply)

    def end(self, success: bool, reason: str) -> None:
        """Report the outcome and half-close the stream."""
        if self._closed:
            return
        self._flush()
        self._stream.send(supervisor_pb2.WorkerMessage(end=supervisor_pb2.EpisodeEnd(success=success, reason=reason)))
        self._closed = True
        self._stream.close(wait_s=self.link.timeout_s)

    def cancel(self) -> None:
        self._closed = True
        self._stream.cancel()

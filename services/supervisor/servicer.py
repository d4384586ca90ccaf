"""SupervisorServicer: translates `agentic_exec.v1.Supervisor` messages to session calls.

The method lives in `session.py` (one episode) and `sessions.py` (all of them); this module only
decodes WorkerMessages, encodes Decisions as Directives and maps errors to status codes:

- a malformed message (bad tensor, empty oneof), a step out of order, a step before EpisodeStart,
  a second EpisodeStart, a message after EpisodeEnd, a duplicate live episode id -> INVALID_ARGUMENT;
- anything else failing inside the supervisor -> INTERNAL.

Either ends that stream only. Its session leaves the live set whichever way the stream ends:
EpisodeEnd ("finished"), the client closing or cancelling without one ("cancelled", through
`context.add_callback` as well as the handler's own exit), or an error ("error").
"""

from __future__ import annotations

import logging
import time
from collections.abc import Iterator

import grpc
import numpy as np

from agentic_exec.contract import ACTION_DIM, PROPRIO_DIM, OracleFacts
from agentic_exec.method.session import Decision, EpisodeInfo, SessionError, StepRecord, SupervisionSession
from agentic_exec.tensor import TensorError, decode_tensor, encode_tensor
from agentic_exec.v1 import supervisor_pb2, supervisor_pb2_grpc
from services.supervisor.sessions import SessionRegistry

log = logging.getLogger(__name__)

SERVICE_NAME = supervisor_pb2.DESCRIPTOR.services_by_name["Supervisor"].full_name


def step_from_proto(message: supervisor_pb2.StepRecord) -> StepRecord:
    """Decode a StepRecord; TensorError names the bad field."""
    privileged = None
    if message.HasField("privileged"):
        privileged = decode_tensor(message.privileged, name="step.privileged", dtype=np.float32, shape=(None,))
    oracle = None
    if message.HasField("oracle"):
        facts = message.oracle
        oracle = OracleFacts(**{name: getattr(facts, name) for name in OracleFacts.__dataclass_fields__})
    return StepRecord(
        step=message.step,
        proprio=decode_tensor(message.proprio, name="step.proprio", dtype=np.float32, shape=(PROPRIO_DIM,)),
        action=decode_tensor(message.action, name="step.action", dtype=np.float32, shape=(ACTION_DIM,)),
        contact=message.contact,
        recovery=message.recovery,
        pushed=message.pushed,
        privileged=privileged,
        oracle=oracle,
    )


def directive_from_decision(decision: Decision) -> supervisor_pb2.Directive:
    directive = supervisor_pb2.Directive(
        nominal_step=decision.nominal_step,
        step=decision.step,
        mode=int(decision.mode),
        q_local=decision.q_local,
        q_global=decision.q_global,
        policy_version=decision.policy_version,
        generation=decision.generation,
        actor_observation=encode_tensor(decision.actor_obs.astype(np.float32, copy=False)),
        log_prob=decision.log_prob,
        value=decision.value,
    )
    if decision.target is not None:
        pose = decision.target.pose
        directive.target_pos.CopyFrom(encode_tensor(pose.pos.astype(np.float32)))
        directive.target_quat.CopyFrom(encode_tensor(pose.quat.astype(np.float32)))
        directive.target_fallback = decision.target.fallback
        if decision.target.gripper is not None:
            directive.target_gripper = decision.target.gripper
        if decision.target.joints is not None:
            directive.target_joints.CopyFrom(encode_tensor(decision.target.joints.astype(np.float32)))
    return directive


class SupervisorServicer(supervisor_pb2_grpc.SupervisorServicer):
    """The Supervisor service over a SessionRegistry (which holds the policy holder)."""

    def __init__(self, registry: SessionRegistry):
        self.registry = registry

    def GetConfig(self, request: supervisor_pb2.GetConfigRequest, context: grpc.ServicerContext):
        policy, version = self.registry.holder.current()
        cfg = self.registry.config
        return supervisor_pb2.SupervisorConfig(
            decision_interval=cfg.decision_interval,
            history_length=cfg.history_length,
            policy=policy.kind,
            policy_version=version,
            generation=policy.generation,
            oracle_facts=policy.reads_oracle_facts,
        )

    def Supervise(
        self, request_iterator: Iterator[supervisor_pb2.WorkerMessage], context: grpc.ServicerContext
    ) -> Iterator[supervisor_pb2.Directive]:
        # One message at a time, in arrival order; a Directive is yielded before the next message
        # is read, so the worker's wait at a decision step is exactly one decision long.
        session: SupervisionSession | None = None

        def _release(status: str = "cancelled", reason: str = "stream ended without EpisodeEnd") -> None:
            if session is not None:
                self.registry.close(session, status, reason=reason)

        # Runs when the rpc terminates for any reason, including a client cancel while this
        # handler is blocked reading; close() is idempotent, so the normal paths may close first.
        context.add_callback(_release)
        try:
            for message in request_iterator:
                received = time.perf_counter()
                kind = message.WhichOneof("kind")
                if kind in ("step", "steps"):
                    records = [message.step] if kind == "step" else message.steps.records
                    for record in records:
                        if session is None:
                            raise SessionError(f"step {record.step} before EpisodeStart")
                        decision = session.step(step_from_proto(record), received_at=received)
                        if decision is not None:
                            directive = directive_from_decision(decision)
                            self.registry.record_decision(decision.mode, (time.perf_counter() - received) * 1000.0)
                            yield directive
                elif kind == "start":
                    if session is not None:
                        raise SessionError(f"second EpisodeStart on the stream of {session.episode_id!r}")
                    start = message.start
                    info = EpisodeInfo(
                        start.episode_id,
                        start.task_id,
                        start.low_level_policy,
                        start.explore,
                        start.seed,
                        start.worker_id,
                        start.sequence,
                    )
                    session = self.registry.open(info)
                elif kind == "end":
                    if session is None:
                        raise SessionError("EpisodeEnd before EpisodeStart")
                    if session.status != "live":
                        raise SessionError(f"second EpisodeEnd for {session.episode_id!r}")
                    self.registry.close(session, "finished", message.end.success, message.end.reason)
                else:
                    raise SessionError("empty WorkerMessage (none of start, step, steps, end is set)")
        except (SessionError, TensorError) as exc:
            _release("error", str(exc))
            context.abort(grpc.StatusCode.INVALID_ARGUMENT, str(exc))
        except grpc.RpcError:
            raise  # the client went away mid-read; the callback closes the session
        except Exception as exc:
            episode = session.episode_id if session is not None else "?"
            log.exception("supervision of episode %r failed", episode)
            _release("error", f"{type(exc).__name__}: {exc}")
            context.abort(grpc.StatusCode.INTERNAL, f"supervisor failed: {type(exc).__name__}: {exc}")
        _release()

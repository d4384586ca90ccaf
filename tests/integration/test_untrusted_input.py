"""Untrusted input at the three gRPC servers, on loopback: poisoned episodes are refused with
INVALID_ARGUMENT and change no weight; a seeded fuzzer sends random and mutated messages to every
rpc of the action server, the supervisor and the trainer (bounded count, a few seconds) and
every server is still SERVING afterwards, with nothing written to the trainer's learner."""

from __future__ import annotations

import random
import threading
import time
from collections import Counter

import grpc
import numpy as np
import pytest
import torch
from grpc_health.v1 import health_pb2, health_pb2_grpc

from agentic_exec.contract import ROW_DIM, STATE_DIM
from agentic_exec.observation import Observation, observation_to_proto
from agentic_exec.tensor import encode_tensor
from agentic_exec.v1 import action_server_pb2, supervisor_pb2, trainer_pb2, trainer_pb2_grpc
from services.action_server.server import ServerConfig, start_server
from services.grpc_auth import with_token
from services.supervisor.server import SupervisorSettings, start_supervisor
from trainer.server import start_trainer
from trainer.settings import TrainerSettings

pytestmark = pytest.mark.timeout(60)

TOKEN = "fuzz-token"
HISTORY = 4
OBS_DIM = HISTORY * ROW_DIM
PRIVILEGED = 3
TASK = "libero_spatial/0"


def _trainer(tmp_path, batch_decisions: int):
    settings = TrainerSettings(
        port=0,
        checkpoint_dir=tmp_path / "ckpt",
        history_length=HISTORY,
        privileged_dim=PRIVILEGED,
        hidden=(8, 8),
        task_id=TASK,
        max_episode_decisions=64,
        ppo={"batch_decisions": batch_decisions, "update_epochs": 1, "num_minibatches": 1},
        grpc_token=TOKEN,
    )
    return start_trainer(settings)


def _weights(trainer) -> dict[str, torch.Tensor]:
    return {k: v.detach().clone() for k, v in trainer.core.learner.network.state_dict().items()}


def _same(a: dict[str, torch.Tensor], b: dict[str, torch.Tensor]) -> bool:
    return a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)


def _episode(sequence: int, n: int = 3, **changes) -> trainer_pb2.TrainingEpisode:
    """A valid episode of TASK for a fresh trainer (generation 1, version 0), then `changes`."""
    message = trainer_pb2.TrainingEpisode(
        worker_id="w", sequence=sequence, episode_id=f"e{sequence}", task_id=TASK, reason="budget", steps=10 * n
    )
    for i in range(n):
        message.decisions.add(
            nominal_step=5 * i,
            actor_observation=encode_tensor(np.full(OBS_DIM, 0.1 * (i + 1), np.float32)),
            privileged=encode_tensor(np.ones(PRIVILEGED, np.float32)),
            log_prob=-1.3,
            value=0.2,
            policy_version=0,
            generation=1,
        )
    message.final_observation.CopyFrom(encode_tensor(np.zeros(OBS_DIM, np.float32)))
    for key, value in changes.items():
        setattr(message, key, value)
    return message


def _poison(name: str, sequence: int) -> trainer_pb2.TrainingEpisode:
    m = _episode(sequence)
    if name == "nan observation":
        m.decisions[1].actor_observation.CopyFrom(encode_tensor(np.full(OBS_DIM, np.nan, np.float32)))
    elif name == "inf privileged":
        m.decisions[0].privileged.CopyFrom(encode_tensor(np.array([0, np.inf, 0], np.float32)))
    elif name == "nan value":
        m.decisions[2].value = float("nan")
    elif name == "wrong shape":
        m.decisions[0].actor_observation.CopyFrom(encode_tensor(np.zeros(OBS_DIM + 1, np.float32)))
    elif name == "wrong dtype":
        m.decisions[0].actor_observation.CopyFrom(encode_tensor(np.zeros(OBS_DIM, np.float64)))
    elif name == "mode out of range":
        m.decisions[1].mode = 7
    elif name == "unknown task":
        m.task_id = "libero_spatial/5"
    elif name == "absurd length":
        m = _episode(sequence, n=65)
    elif name == "negative steps":
        m.steps = -4
    elif name == "unknown end reason":
        m.reason = "teleported"
    return m


POISONS = [
    "nan observation",
    "inf privileged",
    "nan value",
    "wrong shape",
    "wrong dtype",
    "mode out of range",
    "unknown task",
    "absurd length",
    "negative steps",
    "unknown end reason",
]


def test_poisoned_episodes_are_refused_with_invalid_argument_and_change_no_weight(tmp_path):
    trainer = _trainer(tmp_path, batch_decisions=1)  # any accepted decision would start an update
    try:
        with with_token(grpc.insecure_channel(trainer.address), TOKEN) as channel:
            stub = trainer_pb2_grpc.TrainerStub(channel)
            before = _weights(trainer)
            for i, name in enumerate(POISONS):
                with pytest.raises(grpc.RpcError) as info:
                    stub.SubmitEpisode(_poison(name, i), timeout=10)
                assert info.value.code() == grpc.StatusCode.INVALID_ARGUMENT, name
            time.sleep(1.0)  # the update thread wakes every 0.5 s
            status = stub.GetStatus(trainer_pb2.GetStatusRequest(), timeout=10)
            assert (status.policy_version, status.pending_decisions, status.dropped["malformed"]) == (
                0,
                0,
                len(POISONS),
            )
            assert _same(before, _weights(trainer)) and trainer.core.intake.last_sequence == {}
            # The control: the same episode unpoisoned is learned from, so the check above can fail.
            assert stub.SubmitEpisode(_episode(100), timeout=10).accepted
            deadline = time.monotonic() + 30
            while stub.GetStatus(trainer_pb2.GetStatusRequest(), timeout=10).policy_version < 1:
                assert time.monotonic() < deadline, "no update from a valid episode"
                time.sleep(0.05)
            assert not _same(before, _weights(trainer))
    finally:
        trainer.stop(0)


# --- fuzz ---------------------------------------------------------------------------------------

CASES_PER_RPC = 60


def _mutate(rng: random.Random, data: bytes) -> bytes:
    """`data` with a few random byte flips, insertions, deletions or a truncation."""
    out = bytearray(data)
    for _ in range(rng.randint(1, 4)):
        kind = rng.randrange(4)
        if kind == 0 and out:
            out[rng.randrange(len(out))] = rng.randrange(256)
        elif kind == 1:
            out.insert(rng.randrange(len(out) + 1), rng.randrange(256))
        elif kind == 2 and out:
            del out[rng.randrange(len(out))]
        elif out:
            del out[rng.randrange(len(out)) :]
    return bytes(out)


def _random_tensor(rng: random.Random) -> bytes:
    dims = [rng.choice([-1, 0, 1, 3, 7, 2**31 - 1, 2**40]) for _ in range(rng.randint(0, 3))]
    tensor = encode_tensor(np.zeros(1, np.float32))
    tensor.dtype = rng.choice([0, 1, 3, 5, 6, 7, 99])  # 0: unspecified, 99: no DType
    del tensor.shape[:]
    tensor.shape.extend(dims)
    tensor.data = rng.randbytes(rng.choice([0, 3, 4, 28, 100]))
    return tensor.SerializeToString()


def _cases(rng: random.Random, valid: list[bytes], n: int) -> list[bytes]:
    """Mutated valid messages, plain random bytes, and valid ones with a random tensor spliced in."""
    out = []
    for i in range(n):
        kind = i % 3
        if kind == 0:
            out.append(_mutate(rng, rng.choice(valid)))
        elif kind == 1:
            out.append(rng.randbytes(rng.randint(0, 200)))
        else:
            # A random Tensor as field 2, 3 or 10 (observation / tensor fields in these messages).
            field = rng.choice([2, 3, 10, 11])
            payload = _random_tensor(rng)
            out.append(rng.choice(valid) + bytes([(field << 3) | 2]) + _varint(len(payload)) + payload)
    return out


def _varint(n: int) -> bytes:
    out = bytearray()
    while True:
        byte, n = n & 0x7F, n >> 7
        out.append(byte | (0x80 if n else 0))
        if not n:
            return bytes(out)


def _observation(step: int = 0) -> action_server_pb2.InferRequest:
    obs = Observation(state=np.zeros(STATE_DIM, np.float32), task_id=TASK, episode_id="f", step=step, images={})
    return action_server_pb2.InferRequest(request_id=step, observation=observation_to_proto(obs))


def _worker_messages() -> list[bytes]:
    start = supervisor_pb2.WorkerMessage(start=supervisor_pb2.EpisodeStart(episode_id="f", task_id=TASK))
    record = supervisor_pb2.StepRecord(
        step=0, proprio=encode_tensor(np.zeros(16, np.float32)), action=encode_tensor(np.zeros(7, np.float32))
    )
    end = supervisor_pb2.WorkerMessage(end=supervisor_pb2.EpisodeEnd(success=False, reason="budget"))
    return [
        start.SerializeToString(),
        supervisor_pb2.WorkerMessage(step=record).SerializeToString(),
        end.SerializeToString(),
    ]


def _call(channel: grpc.Channel, method: str, kind: str, requests: list[bytes], timeout: float) -> str:
    """Send raw `requests` to `method`; the status code's name ("OK" when it succeeded)."""
    try:
        if kind == "unary":
            channel.unary_unary(method)(requests[0], timeout=timeout)
        elif kind == "server-stream":  # a watch: the first update, if any, then hang up
            call = channel.unary_stream(method)(requests[0], timeout=timeout)
            next(iter(call), None)
            call.cancel()
        else:
            list(channel.stream_stream(method)(iter(requests), timeout=timeout))
    except grpc.RpcError as exc:
        return exc.code().name
    return "OK"


def test_fuzzed_messages_to_every_rpc_crash_and_hang_nothing(tmp_path):
    rng = random.Random(20261221)
    action = start_server(ServerConfig(port=0, backend="constant", grpc_token=TOKEN))
    supervisor = start_supervisor(SupervisorSettings(port=0, rest_port=None, grpc_token=TOKEN))
    trainer = _trainer(tmp_path, batch_decisions=1)
    episodes = [_poison(name, i).SerializeToString() for i, name in enumerate(POISONS)]
    reset = action_server_pb2.ResetRequest(episode_id="f", task_id=TASK, seed=1).SerializeToString()
    rpcs = [
        # (server, method, kind, valid messages, deadline: none of these waits on the client but a watch)
        (action, "/agentic_exec.v1.ActionServer/Infer", "unary", [_observation().SerializeToString()], 5.0),
        (action, "/agentic_exec.v1.ActionServer/InferStream", "stream", [_observation().SerializeToString()], 5.0),
        (action, "/agentic_exec.v1.ActionServer/Reset", "unary", [reset], 5.0),
        (action, "/agentic_exec.v1.ActionServer/GetMetadata", "unary", [b""], 5.0),
        (supervisor, "/agentic_exec.v1.Supervisor/Supervise", "stream", _worker_messages(), 5.0),
        (supervisor, "/agentic_exec.v1.Supervisor/GetConfig", "unary", [b""], 5.0),
        (trainer, "/agentic_exec.v1.Trainer/SubmitEpisode", "unary", episodes, 5.0),
        (trainer, "/agentic_exec.v1.Trainer/WatchPolicy", "server-stream", [b"\x08\x01\x10\x00"], 0.2),
        (trainer, "/agentic_exec.v1.Trainer/GetStatus", "unary", [b""], 5.0),
    ]
    before = _weights(trainer)
    channels = {id(s): with_token(grpc.insecure_channel(s.address), TOKEN) for s in (action, supervisor, trainer)}
    codes: dict[str, Counter] = {}
    started = time.monotonic()
    try:
        for server, method, kind, valid, timeout in rpcs:
            seen = codes.setdefault(method, Counter())
            for case in _cases(rng, valid, CASES_PER_RPC):
                if kind == "stream":  # a few messages in a row, some valid, some not
                    requests = [case, *_cases(rng, valid, rng.randint(0, 3)), *rng.sample(valid, 1)]
                else:
                    requests = [case]
                seen[_call(channels[id(server)], method, kind, requests, timeout)] += 1
        elapsed = time.monotonic() - started
        print(f"fuzz: {sum(map(sum, (c.values() for c in codes.values())))} calls in {elapsed:.1f} s: {codes}")
        for method, seen in codes.items():
            # UNKNOWN is an exception a servicer did not handle; a deadline is a hang (a watch may wait).
            assert "UNKNOWN" not in seen, (method, seen)
            if not method.endswith("WatchPolicy"):
                assert "DEADLINE_EXCEEDED" not in seen, (method, seen)
        for server, service in ((action, "ActionServer"), (supervisor, "Supervisor"), (trainer, "Trainer")):
            stub = health_pb2_grpc.HealthStub(channels[id(server)])
            reply = stub.Check(health_pb2.HealthCheckRequest(service=f"agentic_exec.v1.{service}"), timeout=5)
            assert reply.status == health_pb2.HealthCheckResponse.SERVING, service
        time.sleep(0.7)  # past the update thread's wake-up
        status = trainer_pb2_grpc.TrainerStub(channels[id(trainer)]).GetStatus(trainer_pb2.GetStatusRequest())
        assert status.policy_version == 0 and status.pending_decisions == 0 and status.episodes == 0
        assert _same(before, _weights(trainer)) and trainer.core.intake.last_sequence == {}
        # Strangers: no token, or random ones, on every server.
        for server, method, kind, valid, timeout in rpcs:
            token = rng.choice([None, "", rng.randbytes(8).hex(), TOKEN[:-1], TOKEN + "x"])
            with with_token(grpc.insecure_channel(server.address), token) as stranger:
                assert _call(stranger, method, kind, valid[:1], timeout) == "UNAUTHENTICATED", method
        # And every server still stops at once (a corrupt stream message once left grpcio's stop() hanging).
        for server in (trainer, supervisor, action):
            stopper = threading.Thread(target=server.stop, args=(0,), daemon=True)
            stopper.start()
            stopper.join(15)
            assert not stopper.is_alive(), f"{type(server).__name__}.stop() hangs"
    finally:
        for channel in channels.values():
            channel.close()
        for server in (trainer, supervisor, action):
            server.stop(0)

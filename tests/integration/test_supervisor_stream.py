"""A real supervisor on 127.0.0.1:0 driven over gRPC: one Directive per K nominal steps,
recovery steps, protocol errors isolated to their stream, cancellation, concurrency, a learned
checkpoint loaded through the real path, GetConfig, health, reflection, the process on SIGTERM."""

from __future__ import annotations

import os
import queue
import re
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import grpc
import numpy as np
import pytest
from grpc_health.v1 import health_pb2, health_pb2_grpc
from grpc_reflection.v1alpha import reflection_pb2, reflection_pb2_grpc

from agentic_exec.method.network import NetworkConfig
from agentic_exec.method.policies import LearnedPolicy
from agentic_exec.tensor import decode_tensor, encode_tensor
from agentic_exec.v1 import supervisor_pb2 as pb
from agentic_exec.v1 import supervisor_pb2_grpc
from services.supervisor.server import RunningSupervisor, SupervisorSettings, start_supervisor
from services.supervisor.servicer import SERVICE_NAME

K, L = 5, 20
INVALID = grpc.StatusCode.INVALID_ARGUMENT
_DONE = object()


def start_msg(episode_id: str, **fields) -> pb.WorkerMessage:
    return pb.WorkerMessage(start=pb.EpisodeStart(episode_id=episode_id, task_id="libero_object/2", **fields))


def step_msg(step: int, recovery: bool = False, proprio_dim: int = 16) -> pb.WorkerMessage:
    proprio = np.zeros(proprio_dim, np.float32)
    proprio[:3] = [0.01 * step, 0.0, 1.0]
    proprio[3] = 1.0
    action = np.zeros(7, np.float32)
    action[0] = 0.3
    record = pb.StepRecord(step=step, proprio=encode_tensor(proprio), action=encode_tensor(action), recovery=recovery)
    return pb.WorkerMessage(step=record)


def end_msg(success: bool = True) -> pb.WorkerMessage:
    return pb.WorkerMessage(end=pb.EpisodeEnd(success=success, reason="success" if success else "budget"))


class WorkerStream:
    """A Supervise stream driven message by message, with directives read in the background."""

    def __init__(self, stub: supervisor_pb2_grpc.SupervisorStub):
        self._requests: queue.Queue = queue.Queue()
        self.directives: queue.Queue = queue.Queue()
        self.call = stub.Supervise(iter(self._requests.get, _DONE))
        self.error: grpc.RpcError | None = None
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()

    def _read(self) -> None:
        try:
            for directive in self.call:
                self.directives.put(directive)
        except grpc.RpcError as exc:
            self.error = exc
        self.directives.put(_DONE)

    def send(self, message: pb.WorkerMessage) -> None:
        self._requests.put(message)

    def directive(self, timeout: float = 10.0) -> pb.Directive:
        item = self.directives.get(timeout=timeout)
        assert item is not _DONE, f"stream ended: {self.error}"
        return item

    def close(self) -> grpc.StatusCode:
        """Half-close and wait for the end; returns the final status code."""
        self._requests.put(_DONE)
        self._reader.join(10.0)
        return self.call.code()


@pytest.fixture(scope="module")
def supervisor() -> Iterator[RunningSupervisor]:
    running = start_supervisor(SupervisorSettings(port=0, rest_port=0, policy="always-execute", grace_s=0.5))
    yield running
    running.stop(0)


@pytest.fixture(scope="module")
def stub(supervisor) -> Iterator[supervisor_pb2_grpc.SupervisorStub]:
    with grpc.insecure_channel(supervisor.address) as channel:
        yield supervisor_pb2_grpc.SupervisorStub(channel)


def _run_episode(stub, episode_id: str, n_steps: int, recovery_at=()) -> list[pb.Directive]:
    """A full episode, sent all at once; returns the directives."""

    def messages():
        yield start_msg(episode_id)
        for step in range(n_steps):
            yield step_msg(step, recovery=step in recovery_at)
        yield end_msg()

    return list(stub.Supervise(messages(), timeout=30))


def _wait(predicate, timeout: float = 5.0) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(0.01)
    return predicate()


def test_one_directive_per_k_nominal_steps_answers_its_step(stub, supervisor):
    stream = WorkerStream(stub)
    stream.send(start_msg("interactive"))
    for step in range(23):
        stream.send(step_msg(step))
        if (step + 1) % K == 0:
            d = stream.directive()
            assert (d.nominal_step, d.step, d.mode) == (step + 1, step, pb.EXECUTE)
            obs = decode_tensor(d.actor_observation, dtype=np.float32, shape=(L * 25,))
            assert obs.reshape(L, 25)[-1, 0] == pytest.approx(0.01 * step)
            assert not d.HasField("target_pos") and d.policy_version == 0
    stream.send(end_msg())
    assert stream.close() == grpc.StatusCode.OK
    assert stream.directives.get(timeout=1) is _DONE  # nothing after the 4th directive
    snap = supervisor.registry.snapshot("interactive")
    assert (snap.status, snap.success, snap.steps, snap.nominal_steps, snap.decisions_made) == (
        "finished",
        True,
        23,
        23,
        4,
    )


def test_recovery_steps_do_not_count(stub):
    recovery = {3, 4, 5, 12, 13}
    directives = _run_episode(stub, "with-recovery", 30, recovery_at=recovery)
    assert [d.nominal_step for d in directives] == [5, 10, 15, 20, 25]
    nominal = [s for s in range(30) if s not in recovery]
    assert [d.step for d in directives] == [nominal[n - 1] for n in (5, 10, 15, 20, 25)]


def test_records_batched_in_one_message_are_handled_as_sent_one_by_one(stub, supervisor):
    recovery = {3, 4, 12}
    one_by_one = _run_episode(stub, "unbatched", 30, recovery_at=recovery)

    def batched():
        yield start_msg("batched")
        batch = []
        for step in range(30):
            batch.append(step_msg(step, recovery=step in recovery).step)
            if len(batch) == 7 or step == 29:  # batches that straddle decision steps, too
                yield pb.WorkerMessage(steps=pb.StepRecords(records=batch))
                batch = []
        yield end_msg()

    directives = list(stub.Supervise(batched(), timeout=30))
    assert [(d.nominal_step, d.step, d.mode) for d in directives] == [
        (d.nominal_step, d.step, d.mode) for d in one_by_one
    ]
    assert [d.actor_observation.data for d in directives] == [d.actor_observation.data for d in one_by_one]
    a, b = supervisor.registry.snapshot("unbatched"), supervisor.registry.snapshot("batched")
    assert (b.status, b.steps, b.nominal_steps, b.decisions_made) == (
        a.status,
        a.steps,
        a.nominal_steps,
        a.decisions_made,
    )
    assert b.steps == 30 and b.decisions_made == len(directives) == 5


def test_out_of_order_step_fails_only_its_own_stream(stub, supervisor):
    good = WorkerStream(stub)
    good.send(start_msg("good"))
    for step in range(K):
        good.send(step_msg(step))
    assert good.directive().nominal_step == K

    def broken():
        yield start_msg("broken")
        yield step_msg(0)
        yield step_msg(2)

    with pytest.raises(grpc.RpcError) as info:
        list(stub.Supervise(broken(), timeout=10))
    assert info.value.code() == INVALID and "step 2 out of order, expected 1" in info.value.details()
    assert supervisor.registry.snapshot("broken").status == "error"

    for step in range(K, 2 * K):
        good.send(step_msg(step))
    assert good.directive().nominal_step == 2 * K
    good.send(end_msg())
    assert good.close() == grpc.StatusCode.OK


@pytest.mark.parametrize(
    ("messages", "detail"),
    [
        ([step_msg(0)], "step 0 before EpisodeStart"),
        ([start_msg("dup-a"), start_msg("dup-a")], "second EpisodeStart"),
        ([start_msg("shape"), step_msg(0, proprio_dim=15)], "step.proprio: shape [15], expected [16]"),
        ([start_msg(""), step_msg(0)], "episode_id is empty"),
        ([pb.WorkerMessage()], "empty WorkerMessage"),
        (
            [
                start_msg("bad-batch"),
                pb.WorkerMessage(steps=pb.StepRecords(records=[step_msg(0).step, step_msg(2).step])),
            ],
            "step 2 out of order, expected 1",
        ),
        ([start_msg("after-end"), end_msg(), step_msg(0)], "after the episode finished"),
    ],
)
def test_protocol_violations_are_invalid_argument(stub, messages, detail):
    with pytest.raises(grpc.RpcError) as info:
        list(stub.Supervise(iter(messages), timeout=10))
    assert info.value.code() == INVALID and detail in info.value.details()


def test_duplicate_live_episode_id_is_refused(stub, supervisor):
    first = WorkerStream(stub)
    first.send(start_msg("twin"))
    assert _wait(lambda: (s := supervisor.registry.snapshot("twin")) is not None and s.status == "live")
    with pytest.raises(grpc.RpcError) as info:
        list(stub.Supervise(iter([start_msg("twin")]), timeout=10))
    assert info.value.code() == INVALID and "already has a live session" in info.value.details()
    first.send(end_msg())
    assert first.close() == grpc.StatusCode.OK


def test_cancelled_stream_frees_its_session(stub, supervisor):
    stream = WorkerStream(stub)
    stream.send(start_msg("to-cancel"))
    for step in range(3):
        stream.send(step_msg(step))
    assert _wait(lambda: (s := supervisor.registry.snapshot("to-cancel")) is not None and s.steps == 3)
    stream.call.cancel()
    assert _wait(lambda: supervisor.registry.snapshot("to-cancel").status == "cancelled")
    assert "to-cancel" not in [s.episode_id for s in supervisor.registry.snapshots() if s.status == "live"]
    # the id is free again
    assert len(_run_episode(stub, "to-cancel", 5)) == 1


def test_stream_closed_without_episode_end_is_cancelled(stub, supervisor):
    stream = WorkerStream(stub)
    stream.send(start_msg("half-closed"))
    stream.send(step_msg(0))
    assert stream.close() == grpc.StatusCode.OK
    assert _wait(lambda: supervisor.registry.snapshot("half-closed").status == "cancelled")


def test_eight_concurrent_streams(stub, supervisor):
    results: dict[int, list[pb.Directive]] = {}

    def worker(i: int) -> None:
        results[i] = _run_episode(stub, f"concurrent-{i}", 50, recovery_at={10 + i})

    threads = [threading.Thread(target=worker, args=(i,)) for i in range(8)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(60)
    assert sorted(results) == list(range(8))
    for directives in results.values():
        assert [d.nominal_step for d in directives] == [5, 10, 15, 20, 25, 30, 35, 40, 45]
    assert all(supervisor.registry.snapshot(f"concurrent-{i}").status == "finished" for i in range(8))
    stats = supervisor.registry.stats()
    assert stats.decision_latency_ms.p99 is not None and stats.decisions["EXECUTE"] >= 72


def test_get_config_health_and_reflection(stub, supervisor):
    config = stub.GetConfig(pb.GetConfigRequest(), timeout=5)
    assert (config.decision_interval, config.history_length, config.policy, config.policy_version) == (
        K,
        L,
        "always-execute",
        0,
    )
    with grpc.insecure_channel(supervisor.address) as channel:
        health = health_pb2_grpc.HealthStub(channel)
        for service in ("", SERVICE_NAME):
            reply = health.Check(health_pb2.HealthCheckRequest(service=service), timeout=5)
            assert reply.status == health_pb2.HealthCheckResponse.SERVING
        reflection = reflection_pb2_grpc.ServerReflectionStub(channel)
        request = reflection_pb2.ServerReflectionRequest(list_services="")
        reply = next(reflection.ServerReflectionInfo(iter([request]), timeout=5))
        assert SERVICE_NAME in {s.name for s in reply.list_services_response.service}


def test_learned_checkpoint_through_the_real_path(tmp_path):
    """Random small weights written here, loaded by the server from settings.policy = PATH."""
    cfg = NetworkConfig(obs_dim=L * 25, actor_hidden=(32, 32), critic_hidden=(32,))
    path = LearnedPolicy.random(cfg, seed=11, policy_version=3).save_checkpoint(tmp_path / "policy.safetensors")
    running = start_supervisor(SupervisorSettings(port=0, rest_port=None, policy=str(path), grace_s=0.5))
    try:
        with grpc.insecure_channel(running.address) as channel:
            stub = supervisor_pb2_grpc.SupervisorStub(channel)
            config = stub.GetConfig(pb.GetConfigRequest(), timeout=5)
            assert (config.policy, config.policy_version) == ("learned", 3)

            def messages():
                yield start_msg("learned", explore=True, seed=4)
                for step in range(20):
                    yield step_msg(step)

            directives = list(stub.Supervise(messages(), timeout=30))
            assert len(directives) == 4
            for d in directives:
                assert d.policy_version == 3 and d.log_prob < 0 and d.value != 0
                assert d.HasField("target_pos") == (d.mode in (pb.RETRY, pb.REPAIR))
            # hot swap: the next stream's decisions carry the new version
            newer = LearnedPolicy.random(cfg, seed=12, policy_version=4).save_checkpoint(tmp_path / "v4.safetensors")
            assert running.holder.load_checkpoint(newer) == 4
            assert {d.policy_version for d in list(stub.Supervise(messages(), timeout=30))} == {4}
    finally:
        running.stop(0)


# --- the process: CLI, SIGTERM ----------------------------------------------------------------


def test_cli_serves_until_sigterm_then_exits_cleanly(tmp_path):
    root = Path(__file__).resolve().parents[2]
    env = {**os.environ, "PYTHONPATH": str(root), "AGENTIC_EXEC_SUPERVISOR_HISTORY_LENGTH": "10"}
    argv = [sys.executable, "-m", "agentic_exec.cli", "supervise", "--policy", "threshold", "--port", "0"]
    proc = subprocess.Popen(argv, cwd=root, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    try:
        for line in proc.stderr:
            if found := re.search(r"supervisor listening on 127\.0\.0\.1:(\d+)", line):
                break
        else:
            pytest.fail(f"supervisor exited with {proc.wait()} before reporting its port")
        with grpc.insecure_channel(f"127.0.0.1:{found.group(1)}") as channel:
            config = supervisor_pb2_grpc.SupervisorStub(channel).GetConfig(pb.GetConfigRequest(), timeout=10)
        assert (config.policy, config.history_length) == ("threshold", 10)  # the environment was read
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=20) == 0
    finally:
        if proc.poll() is None:
            proc.kill()
        proc.stderr.close()


def test_cli_reports_a_bad_policy_in_one_line(tmp_path):
    root = Path(__file__).resolve().parents[2]
    argv = [sys.executable, "-m", "agentic_exec.cli", "supervise", "--policy", "nonsense", "--port", "0"]
    done = subprocess.run(argv, cwd=root, capture_output=True, text=True, timeout=60)
    assert done.returncode == 2
    assert "error: unknown policy 'nonsense'" in done.stderr and "Traceback" not in done.stderr


def test_rest_api_of_a_started_supervisor_shows_a_live_stream(stub, supervisor):
    """The REST API started with the supervisor reads the same registry the stream writes."""
    import httpx

    stream = WorkerStream(stub)
    stream.send(start_msg("rest-visible"))
    for step in range(K):
        stream.send(step_msg(step))
    stream.directive()
    base = supervisor.rest.url
    assert httpx.get(f"{base}/readyz", timeout=5).status_code == 200
    live = httpx.get(f"{base}/v1/sessions", timeout=5).json()
    assert any(s["episode_id"] == "rest-visible" and s["nominal_steps"] == K for s in live["sessions"])
    stream.send(end_msg())
    assert stream.close() == grpc.StatusCode.OK
    assert _wait(
        lambda: all(s["episode_id"] != "rest-visible" for s in httpx.get(f"{base}/v1/sessions").json()["sessions"])
    )

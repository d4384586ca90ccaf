"""Dynamic batching in a real ActionServer on 127.0.0.1:0: requests from several InferStreams
and unary calls answered by one batched backend call, each reply to its own caller; deadlines
and refusals per request; the `--max-batch` settings. The backend holds its first call on a
gate so later requests queue behind it: batches are made by events, not timing."""

from __future__ import annotations

import argparse
import threading
import time
from collections.abc import Iterator

import grpc
import numpy as np
import pytest

from agentic_exec.observation import STATE_DIM, Observation
from agentic_exec.policy import BackendError
from agentic_exec.settings_cli import model_overrides
from services.action_server import cli
from services.action_server.backend import create_backend
from services.action_server.client import ActionClient, ActionServerError, RemoteBackend
from services.action_server.server import RunningServer, ServerConfig, start_server
from services.backends.constant import ConstantBackend

WAIT = 10.0


def _obs(episode: str, step: int = 0, instruction: str = "") -> Observation:
    return Observation(
        state=np.zeros(STATE_DIM, np.float32),
        task_id="libero_spatial/0",
        episode_id=episode,
        step=step,
        instruction=instruction,
    )


class GatedBackend(ConstantBackend):
    """Fills its one-row chunk with obs.step; "refuse" is refused. The first batch waits for
    `gate`; every batch is recorded as [(episode, step), ...]."""

    def __init__(self) -> None:
        super().__init__(action_dim=7, chunk_size=1, max_batch=4)
        self.gate, self.entered = threading.Event(), threading.Event()
        self.batches: list[list[tuple[str, int]]] = []

    def infer_batch(self, observations):
        self.batches.append([(o.episode_id, o.step) for o in observations])
        if len(self.batches) == 1:
            self.entered.set()
            assert self.gate.wait(WAIT)
        return [
            BackendError("task not supported") if o.instruction == "refuse" else np.full((1, 7), o.step, np.float32)
            for o in observations
        ]

    def seen(self) -> list[tuple[str, int]]:
        return [item for batch in self.batches for item in batch]


@pytest.fixture
def gated() -> Iterator[tuple[GatedBackend, RunningServer]]:
    backend = GatedBackend()
    running = start_server(ServerConfig(port=0, backend="gated", batch_wait_ms=0), backend=backend)
    assert running.batcher is not None and running.batcher.max_batch == 4
    yield backend, running
    backend.gate.set()
    running.stop(0)


def _in_thread(fn, *args) -> dict:
    """Run fn(*args) in a thread; the dict gets "result" or "error", and "thread"."""
    out: dict = {}

    def run():
        try:
            out["result"] = fn(*args)
        except Exception as exc:  # reported to the test
            out["error"] = exc

    out["thread"] = threading.Thread(target=run, daemon=True)
    out["thread"].start()
    return out


def _hold(backend: GatedBackend, client: ActionClient) -> dict:
    """A first call the backend holds at its gate, so the next requests queue up."""
    client.reset("hold", "libero_spatial/0")
    held = _in_thread(client.infer, _obs("hold"))
    assert backend.entered.wait(WAIT)
    return held


def _wait_queued(running: RunningServer, n: int) -> None:
    deadline = time.monotonic() + WAIT
    while running.batcher.queued() < n:
        assert time.monotonic() < deadline, f"{running.batcher.queued()} requests queued, expected {n}"
        time.sleep(0.01)


def _result(call: dict):
    call["thread"].join(WAIT)
    if "error" in call:
        raise call["error"]
    return call["result"]


def test_streams_and_unary_calls_share_one_batch_and_each_gets_its_own_reply(gated) -> None:
    backend, running = gated
    remotes = [RemoteBackend(running.address, timeout_s=WAIT) for _ in range(3)]
    try:
        with ActionClient(running.address, timeout_s=WAIT, retries=0) as client:
            held = _hold(backend, client)
            calls = []
            for i, remote in enumerate(remotes):
                remote.reset(f"stream{i}", "libero_spatial/0")
                calls.append(_in_thread(remote.infer, _obs(f"stream{i}", step=10 + i)))
            client.reset("unary", "libero_spatial/0")
            calls.append(_in_thread(client.infer, _obs("unary", step=20)))
            _wait_queued(running, 4)
            backend.gate.set()
            assert _result(held)[0, 0] == 0
            assert [_result(call)[0, 0] for call in calls] == [10, 11, 12, 20]
    finally:
        for remote in remotes:
            remote.close()
    assert sorted(backend.batches[1]) == [("stream0", 10), ("stream1", 11), ("stream2", 12), ("unary", 20)]


def test_a_request_whose_deadline_passes_in_the_queue_never_reaches_the_backend(gated) -> None:
    backend, running = gated
    with ActionClient(running.address, timeout_s=WAIT, retries=0) as client:
        held = _hold(backend, client)
        client.reset("late", "libero_spatial/0")
        hasty = ActionClient(running.address, timeout_s=0.3, retries=0)
        with hasty, pytest.raises(ActionServerError) as raised:
            hasty.infer(_obs("late"))
        assert raised.value.code == grpc.StatusCode.DEADLINE_EXCEEDED
        backend.gate.set()
        _result(held)
        client.reset("after", "libero_spatial/0")
        assert client.infer(_obs("after", 3))[0, 0] == 3
    assert ("late", 0) not in backend.seen()


def test_a_refused_request_fails_alone_and_its_batch_mates_are_answered(gated) -> None:
    backend, running = gated
    with ActionClient(running.address, timeout_s=WAIT, retries=0) as client:
        held = _hold(backend, client)
        for name in ("good", "bad"):
            client.reset(name, "libero_spatial/0")
        good = _in_thread(client.infer, _obs("good", 7))
        bad = _in_thread(client.infer, _obs("bad", 1, instruction="refuse"))
        _wait_queued(running, 2)
        backend.gate.set()
        _result(held)
        assert _result(good)[0, 0] == 7
        with pytest.raises(ActionServerError) as raised:
            _result(bad)
        assert raised.value.code == grpc.StatusCode.INVALID_ARGUMENT and "task not supported" in raised.value.details
    assert sorted(backend.batches[1]) == [("bad", 1), ("good", 7)]


@pytest.mark.parametrize(
    "max_batch,backend_batch,served", [(0, 1, None), (0, 4, 4), (1, 4, None), (6, 1, 6), (6, 4, 6)]
)
def test_max_batch_zero_is_the_backends_own_and_one_turns_batching_off(max_batch, backend_batch, served) -> None:
    backend = ConstantBackend(max_batch=backend_batch)
    running = start_server(ServerConfig(port=0, backend="constant", max_batch=max_batch), backend=backend)
    try:
        assert (running.batcher.max_batch if running.batcher else None) == served
        with ActionClient(running.address, timeout_s=WAIT, retries=0) as client:
            client.reset("e", "libero_spatial/0")
            assert client.infer(_obs("e")).shape == (1, 7)
    finally:
        running.stop(0)


def test_serve_takes_max_batch_and_batch_wait_ms() -> None:
    parser = argparse.ArgumentParser()
    cli.add_parser(parser.add_subparsers())
    args = parser.parse_args(["serve", "--backend", "constant", "--max-batch", "8", "--batch-wait-ms", "2.5"])
    cfg = ServerConfig(**model_overrides(args, ServerConfig))
    assert (cfg.max_batch, cfg.batch_wait_ms) == (8, 2.5)
    assert ServerConfig(backend="scripted").batch_size(create_backend("scripted")) == 1  # off for the expert


def test_the_adapters_say_their_servers_do_not_batch() -> None:
    from services.adapters.lerobot import LeRobotBackend
    from services.adapters.openpi import OpenpiBackend
    from services.adapters.openvla import OpenVLABackend

    for adapter in (OpenpiBackend, OpenVLABackend, LeRobotBackend):
        assert ServerConfig(backend="x").batch_size(adapter) == 1, adapter.__name__

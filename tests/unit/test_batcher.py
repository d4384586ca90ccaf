"""The action server's dynamic batching (services.action_server.batcher) over a recording
backend: what goes into a batch, in which order, and how one request fails alone. The backend
holds its first call on a gate so the next requests queue up behind it: batches are made
deterministic by events, never by timing."""

from __future__ import annotations

import threading

import numpy as np
import pytest

from agentic_exec.contract import BackendMetadata
from agentic_exec.observation import STATE_DIM, Observation
from agentic_exec.policy import BackendError, PolicyBackend
from services.action_server.batcher import Batcher, BatcherClosed, DeadlineExpired

WAIT = 10.0  # seconds any future may take before the test fails


def _obs(episode: str, step: int = 0, instruction: str = "") -> Observation:
    return Observation(
        state=np.zeros(STATE_DIM, np.float32), episode_id=episode, task_id="t/0", step=step, instruction=instruction
    )


class GatedBackend(PolicyBackend):
    """Answers each observation with [[step]]; "refuse" is refused (BackendError), "crash" makes
    infer_batch raise for the whole batch and infer raise for that one. The first batch waits
    for `gate`; every batch is recorded as [(episode, step), ...]."""

    max_batch = 8

    def __init__(self) -> None:
        self.gate, self.entered = threading.Event(), threading.Event()
        self.batches: list[list[tuple[str, int]]] = []
        self.alone: list[tuple[str, int]] = []

    def metadata(self) -> BackendMetadata:
        return BackendMetadata(backend="gated", version="1", chunk_size=1, action_dim=1)

    def reset(self, episode_id, task_id, seed=0) -> None:
        pass

    def infer(self, obs):
        self.alone.append((obs.episode_id, obs.step))
        if obs.instruction in ("refuse", "crash"):
            raise BackendError(f"{obs.instruction} {obs.episode_id}")
        return np.full((1, 1), obs.step, np.float32)

    def infer_batch(self, observations):
        self.batches.append([(o.episode_id, o.step) for o in observations])
        if len(self.batches) == 1:
            self.entered.set()
            assert self.gate.wait(WAIT)
        if any(o.instruction == "crash" for o in observations):
            raise RuntimeError("the batch broke")
        return [
            BackendError("refused") if o.instruction == "refuse" else np.full((1, 1), o.step, np.float32)
            for o in observations
        ]


@pytest.fixture
def gated():
    backend = GatedBackend()
    batcher = Batcher(backend, max_batch=3, wait_s=0.0)
    yield backend, batcher
    backend.gate.set()
    batcher.close()


def _hold(backend: GatedBackend, batcher: Batcher):
    """Submit a first request and wait until the backend holds it at the gate."""
    first = batcher.submit(_obs("first"))
    assert backend.entered.wait(WAIT)
    return first


def test_requests_queued_behind_a_batch_go_together_in_arrival_order_up_to_max_batch(gated):
    backend, batcher = gated
    first = _hold(backend, batcher)
    futures = [batcher.submit(_obs(f"e{i}", step=i)) for i in range(5)]
    backend.gate.set()
    assert first.result(WAIT)[0][0, 0] == 0
    answers = [f.result(WAIT)[0][0, 0] for f in futures]
    assert answers == [0, 1, 2, 3, 4]  # each reply is its own request's
    assert backend.batches == [[("first", 0)], [("e0", 0), ("e1", 1), ("e2", 2)], [("e3", 3), ("e4", 4)]]
    assert batcher.stats.sizes == {1: 1, 3: 1, 2: 1}


def test_an_episode_is_never_twice_in_one_batch_and_its_steps_keep_their_order(gated):
    backend, batcher = gated
    _hold(backend, batcher)
    futures = [batcher.submit(_obs(e, s)) for e, s in [("a", 0), ("a", 1), ("b", 0), ("a", 2)]]
    backend.gate.set()
    assert [f.result(WAIT)[0][0, 0] for f in futures] == [0, 1, 0, 2]
    assert backend.batches[1:] == [[("a", 0), ("b", 0)], [("a", 1)], [("a", 2)]]


def test_an_expired_request_is_answered_deadline_expired_and_left_out_of_the_batch(gated):
    backend, batcher = gated
    _hold(backend, batcher)
    late = batcher.submit(_obs("late"), deadline=0.0)  # the monotonic clock is long past 0
    on_time = batcher.submit(_obs("on-time", 5))
    backend.gate.set()
    with pytest.raises(DeadlineExpired):
        late.result(WAIT)
    assert on_time.result(WAIT)[0][0, 0] == 5
    assert backend.batches[1:] == [[("on-time", 5)]] and batcher.stats.expired == 1


def test_a_caller_whose_timeout_passes_in_the_queue_gets_deadline_expired(gated):
    backend, batcher = gated
    _hold(backend, batcher)
    with pytest.raises(DeadlineExpired):
        batcher.infer(_obs("impatient"), timeout_s=0.01)
    backend.gate.set()
    assert batcher.infer(_obs("next", 1), timeout_s=WAIT)[0][0, 0] == 1
    assert ("impatient", 0) not in [item for batch in backend.batches for item in batch]


def test_an_abandoned_request_is_dropped(gated):
    backend, batcher = gated
    _hold(backend, batcher)
    gone = batcher.submit(_obs("gone"), alive=lambda: False)
    kept = batcher.submit(_obs("kept", 2), alive=lambda: True)
    backend.gate.set()
    assert kept.result(WAIT)[0][0, 0] == 2
    assert gone.cancelled() and backend.batches[1:] == [[("kept", 2)]]


def test_a_refused_request_fails_alone(gated):
    backend, batcher = gated
    _hold(backend, batcher)
    good = batcher.submit(_obs("good", 3))
    bad = batcher.submit(_obs("bad", instruction="refuse"))
    backend.gate.set()
    assert good.result(WAIT)[0][0, 0] == 3
    with pytest.raises(BackendError, match="refused"):
        bad.result(WAIT)
    assert backend.alone == []  # answered in one batch


def test_a_batch_that_breaks_is_answered_request_by_request(gated):
    backend, batcher = gated
    _hold(backend, batcher)
    good = batcher.submit(_obs("good", 4))
    bad = batcher.submit(_obs("bad", instruction="crash"))
    backend.gate.set()
    assert good.result(WAIT)[0][0, 0] == 4
    with pytest.raises(BackendError, match="crash bad"):
        bad.result(WAIT)
    assert backend.alone == [("good", 4), ("bad", 0)]


def test_a_batch_waits_for_every_registered_caller_then_closes_without_its_wait():
    backend = GatedBackend()
    backend.gate.set()
    batcher = Batcher(backend, max_batch=8, wait_s=1e3)  # a batch would wait 1000 s for a missing caller
    try:
        with batcher.caller(), batcher.caller():
            first = batcher.submit(_obs("a"))
            second = batcher.submit(_obs("b", 1))
            assert [first.result(WAIT)[0][0, 0], second.result(WAIT)[0][0, 0]] == [0, 1]
        assert backend.batches == [[("a", 0), ("b", 1)]]
    finally:
        batcher.close()


def test_close_fails_what_is_queued_and_refuses_new_requests(gated):
    backend, batcher = gated
    _hold(backend, batcher)
    queued = batcher.submit(_obs("queued"))
    closer = threading.Thread(target=batcher.close)
    closer.start()
    backend.gate.set()
    closer.join(WAIT)
    with pytest.raises(BatcherClosed):
        queued.result(WAIT)
    with pytest.raises(BatcherClosed):
        batcher.submit(_obs("after"))


def test_the_default_infer_batch_answers_one_by_one_with_each_failure_its_own():
    backend = GatedBackend()
    results = PolicyBackend.infer_batch(backend, [_obs("a", 1), _obs("b", instruction="refuse"), _obs("c", 2)])
    assert results[0][0, 0] == 1 and isinstance(results[1], BackendError) and results[2][0, 0] == 2
    assert backend.alone == [("a", 1), ("b", 0), ("c", 2)]

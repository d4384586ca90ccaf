"""`Batcher`: dynamic batching of inference requests in front of one PolicyBackend.

Callers (the action server's gRPC threads, one per open InferStream or unary Infer) hand in
one observation each with `infer(obs, timeout, alive)` and block; one batching thread gathers
the queued requests and answers them with one `backend.infer_batch` call:

- a batch closes when it holds `max_batch` requests, or `wait_s` after its first request
  arrived, or as soon as every registered caller (`caller()`) has a request queued, since no
  one else can join (so a single worker never waits);
- requests are taken in arrival order, and never two of one episode in one batch: the later
  one waits for the next batch, so an episode's steps reach the backend in the order sent;
- a request whose deadline passed while it waited is answered DeadlineExpired and left out;
  one whose caller went away (`alive()` false: the RPC was cancelled) is dropped;
- each request gets its own result; a failure `infer_batch` reports for one request is that
  request's alone. When `infer_batch` itself raises, each request of the batch is retried
  alone through `backend.infer`, so the request that broke the batch fails alone.

No gRPC here: the servicer maps DeadlineExpired and the backend's errors to status codes.
"""

from __future__ import annotations

import contextlib
import logging
import threading
import time
from collections import deque
from collections.abc import Callable, Iterator
from concurrent.futures import CancelledError, Future
from concurrent.futures import TimeoutError as FutureTimeout
from dataclasses import dataclass, field

import numpy as np

from agentic_exec.observation import Observation
from agentic_exec.policy import PolicyBackend

log = logging.getLogger(__name__)


class DeadlineExpired(Exception):
    """The request's deadline passed before the backend took it."""


class Abandoned(Exception):
    """The request's caller went away (its RPC was cancelled) before a batch took it."""


class BatcherClosed(RuntimeError):
    """The batcher was closed before the request was answered."""


@dataclass
class BatchStats:
    """Counters since start (read them for monitoring; written by the batching thread only)."""

    batches: int = 0
    requests: int = 0
    expired: int = 0
    dropped: int = 0
    #: batch size -> number of batches of that size.
    sizes: dict[int, int] = field(default_factory=dict)


@dataclass
class _Request:
    obs: Observation
    arrived: float
    deadline: float | None
    alive: Callable[[], bool] | None
    future: Future = field(default_factory=Future)


class Batcher:
    """Gathers requests into batches for `backend.infer_batch` (module docstring).

    `max_batch` >= 1 requests per call; `wait_s` >= 0 the longest a batch waits for more after
    its first request. Results are (actions, backend milliseconds of the batch call). Thread-safe;
    `close()` stops the thread and fails what is still queued with BatcherClosed."""

    def __init__(
        self,
        backend: PolicyBackend,
        max_batch: int,
        wait_s: float,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        if max_batch < 1 or wait_s < 0:
            raise ValueError(f"need max_batch >= 1 and wait_s >= 0, got {max_batch} and {wait_s}")
        self.backend, self.max_batch, self.wait_s, self._clock = backend, max_batch, wait_s, clock
        self.stats = BatchStats()
        self._queue: deque[_Request] = deque()
        self._callers = 0
        self._closed = False
        self._cond = threading.Condition()
        self._thread = threading.Thread(target=self._run, name="infer-batcher", daemon=True)
        self._thread.start()

    # --- callers ----------------------------------------------------------------------------

    @contextlib.contextmanager
    def caller(self) -> Iterator[None]:
        """Registers a caller that may send requests (an open stream) for the `with` block, so a
        batch stops waiting once every registered caller has a request queued."""
        with self._cond:
            self._callers += 1
        try:
            yield
        finally:
            with self._cond:
                self._callers -= 1
                self._cond.notify_all()

    def submit(
        self, obs: Observation, deadline: float | None = None, alive: Callable[[], bool] | None = None
    ) -> Future:
        """Queue `obs`; the Future gets (actions, batch ms) or the request's exception.
        `deadline` is on the batcher's clock (time.monotonic by default)."""
        request = _Request(obs, self._clock(), deadline, alive)
        with self._cond:
            if self._closed:
                raise BatcherClosed("the action server is shutting down")
            self._queue.append(request)
            self._cond.notify_all()
        return request.future

    def infer(
        self, obs: Observation, timeout_s: float | None = None, alive: Callable[[], bool] | None = None
    ) -> tuple[np.ndarray, float]:
        """(actions, batch ms) for `obs`, blocking. DeadlineExpired when `timeout_s` passes before
        the backend takes the request (once it has, the call waits for its result); the request's
        own exception when it failed."""
        deadline = None if timeout_s is None else self._clock() + timeout_s
        future = self.submit(obs, deadline, alive)
        try:
            return future.result(timeout=timeout_s)
        except FutureTimeout:
            if future.cancel():  # still queued: it never reaches the backend
                raise DeadlineExpired(f"no batch took the request within {timeout_s:.3f} s") from None
            return future.result()
        except CancelledError:
            raise Abandoned("the call was cancelled before a batch took it") from None

    def queued(self) -> int:
        """Requests waiting for a batch now."""
        with self._cond:
            return len(self._queue)

    def close(self) -> None:
        """Stop the batching thread after the batch in progress; fail what is still queued."""
        with self._cond:
            self._closed = True
            self._cond.notify_all()
        self._thread.join()
        while self._queue:
            request = self._queue.popleft()
            if request.future.set_running_or_notify_cancel():
                request.future.set_exception(BatcherClosed("the action server is shutting down"))

    # --- the batching thread ----------------------------------------------------------------

    def _run(self) -> None:
        while True:
            batch = self._gather()
            if batch is None:
                return
            if batch:
                self._answer(batch)

    def _gather(self) -> list[_Request] | None:
        """The next batch (possibly empty when all queued requests expired); None once closed."""
        with self._cond:
            while not self._queue and not self._closed:
                self._cond.wait()
            if self._closed:
                return None
            close_at = self._queue[0].arrived + self.wait_s
            while not self._closed:
                enough = min(self.max_batch, max(self._callers, 1))
                remaining = close_at - self._clock()
                if len(self._queue) >= enough or remaining <= 0:
                    break
                self._cond.wait(remaining)
            return self._take()

    def _take(self) -> list[_Request]:
        """Up to max_batch queued requests in arrival order, one per episode; expired and
        abandoned ones are answered and removed. Called with the lock held."""
        now, batch, episodes, later = self._clock(), [], set(), deque()
        while self._queue and len(batch) < self.max_batch:
            request = self._queue.popleft()
            if request.obs.episode_id in episodes:
                later.append(request)  # the episode's earlier step is in this batch
                continue
            if request.alive is not None and not request.alive():
                request.future.cancel()
                self.stats.dropped += 1
                continue
            if not request.future.set_running_or_notify_cancel():
                continue  # its caller gave up (deadline) already
            if request.deadline is not None and now >= request.deadline:
                request.future.set_exception(DeadlineExpired("the deadline passed while the request was queued"))
                self.stats.expired += 1
                continue
            episodes.add(request.obs.episode_id)
            batch.append(request)
        self._queue.extendleft(reversed(later))
        return batch

    def _answer(self, batch: list[_Request]) -> None:
        observations = [r.obs for r in batch]
        start = time.perf_counter()
        try:
            results = self.backend.infer_batch(observations)
            if len(results) != len(batch):
                raise RuntimeError(f"infer_batch returned {len(results)} results for {len(batch)} observations")
        except Exception:
            log.exception("infer_batch failed for a batch of %d; answering each request alone", len(batch))
            results = [_alone(self.backend, obs) for obs in observations]
        ms = (time.perf_counter() - start) * 1000.0
        stats = self.stats
        stats.batches += 1
        stats.requests += len(batch)
        stats.sizes[len(batch)] = stats.sizes.get(len(batch), 0) + 1
        for request, result in zip(batch, results, strict=True):
            if isinstance(result, BaseException):
                request.future.set_exception(result)
            else:
                request.future.set_result((result, ms))


def _alone(backend: PolicyBackend, obs: Observation) -> np.ndarray | Exception:
    try:
        return backend.infer(obs)
    except Exception as exc:  # this request's failure, reported to its caller
        return exc

"""The rollout coordinator's pool of simulation worker processes, which survives killed workers.

Each worker is a spawned process with its own duplex pipe to the coordinator (no queue shared
between workers: a worker killed while writing can only break its own pipe, never block the
others). The protocol on a pipe:

    worker -> coordinator   ("idle", {})                  ready for a job
                            ("startup", {...})            env timings
                            ("episode", summary)          an episode finished (its .npz is saved)
                            ("error", {"error", "trace"}) a failure that a restart would not fix
    coordinator -> worker   [EpisodeSpec, ...]            a job (one task's episodes)
                            None                          no more work: exit

The coordinator therefore knows which job each worker holds and which of its episodes are
finished. When a worker process dies without reporting an error (SIGKILL, out of memory, a
segfault in the simulator), the unfinished episodes of its job -- the interrupted one included,
whose partial data is never written -- go back to the front of the queue and a new worker
process takes its slot. Every episode is counted once: a finished episode reported twice (a worker
killed after reporting it, its job re-run) is ignored the second time.
"""

from __future__ import annotations

import contextlib
import logging
import multiprocessing as mp
import time
import traceback
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from multiprocessing.connection import Connection, wait

log = logging.getLogger(__name__)


class PoolError(RuntimeError):
    """A worker reported an error, or workers kept dying; the message says which."""


def _worker_main(slot: int, conn: Connection, target: str, supervisor_target: str | None, cfg) -> None:
    """Entry of a worker process: ask for jobs until told to stop; episodes are run by run_jobs."""
    logging.basicConfig(level=logging.WARNING)
    import sim_worker.env  # noqa: F401 - quiets robosuite's import-time warnings before LIBERO loads it

    t0 = time.perf_counter()
    import libero.libero.envs  # noqa: F401 - timed: LIBERO, robosuite and MuJoCo import

    import_s = time.perf_counter() - t0
    from sim_worker.rollout import run_jobs

    def emit(kind, payload) -> bool:
        if kind == "startup":
            payload["import_s"] = import_s
        conn.send((kind, payload))
        return False  # the coordinator stops a parallel run by terminating its workers

    def jobs():
        while True:
            conn.send(("idle", {}))
            job = conn.recv()
            if job is None:
                return
            yield job

    try:
        # One connection and one env per task for the worker's whole life, not per job.
        run_jobs(slot, target, jobs(), cfg, emit, supervisor_target)
    except BaseException as exc:  # reported to the coordinator, which stops the run
        with contextlib.suppress(OSError):
            conn.send(("error", {"error": f"{type(exc).__name__}: {exc}", "trace": traceback.format_exc()}))
    finally:
        conn.close()


@dataclass
class _Slot:
    index: int
    process: mp.Process
    conn: Connection
    #: Unfinished episodes of the job this worker holds (empty when idle).
    job: list = field(default_factory=list)
    #: True once the worker was told to exit.
    released: bool = False


def run_pool(
    jobs: list[list],
    workers: int,
    worker_args: tuple,
    on_event: Callable[[str, dict], bool],
    max_restarts: int,
) -> None:
    """Run `jobs` (lists of EpisodeSpec) on `workers` processes; `worker_args` are
    (target, supervisor_target, cfg) for `_worker_main`.

    `on_event(kind, payload)` gets "startup" and "episode" events (each episode once); when it
    returns True the run stops (workers terminated, unfinished episodes discarded). A worker that
    dies silently is replaced, at most `max_restarts` times in all; PoolError after that, or at
    once when a worker reports an error."""
    ctx = mp.get_context("spawn")  # not fork: the parent holds gRPC threads, which do not survive a fork
    pending = deque(jobs)
    finished: set[str] = set()
    slots: dict[int, _Slot] = {}
    restarts = 0

    def start(index: int) -> None:
        parent, child = ctx.Pipe(duplex=True)
        proc = ctx.Process(target=_worker_main, args=(index, child, *worker_args), daemon=True)
        proc.start()
        child.close()  # the parent's copy: EOF on `parent` once the worker is gone
        slots[index] = _Slot(index, proc, parent)

    def handle(slot: _Slot, kind: str, payload: dict) -> bool:
        """True to stop the run."""
        if kind == "idle":
            while pending:
                job = [s for s in pending.popleft() if s.episode_id not in finished]
                if job:
                    slot.job = job
                    slot.conn.send(job)
                    return False
            slot.released = True
            slot.conn.send(None)
            return False
        if kind == "error":
            log.debug("worker %d trace:\n%s", slot.index, payload.get("trace", ""))
            raise PoolError(payload["error"])
        if kind == "episode":
            slot.job = [s for s in slot.job if s.episode_id != payload["episode_id"]]
            if payload["episode_id"] in finished:
                return False
            finished.add(payload["episode_id"])
        return on_event(kind, payload)

    for i in range(min(workers, len(jobs))):
        start(i)
    try:
        while slots:
            ready = set(wait([s.conn for s in slots.values()] + [s.process.sentinel for s in slots.values()], 1.0))
            for slot in list(slots.values()):
                broken = False
                if slot.conn in ready or slot.process.sentinel in ready:
                    try:
                        while slot.conn.poll():
                            kind, payload = slot.conn.recv()
                            if handle(slot, kind, payload):
                                return
                    except (EOFError, OSError):  # the worker is gone (possibly mid-message)
                        broken = True
                if not (broken or slot.process.sentinel in ready):
                    continue
                slot.process.join(timeout=5)
                if slot.process.is_alive():  # its pipe broke but it lives on: end it
                    slot.process.kill()
                    slot.process.join()
                slot.conn.close()
                del slots[slot.index]
                if slot.released and slot.process.exitcode == 0:
                    continue
                restarts += 1
                lost = [s for s in slot.job if s.episode_id not in finished]
                log.warning(
                    "worker %d exited with code %s holding %d unfinished episode(s); %s",
                    slot.index,
                    slot.process.exitcode,
                    len(lost),
                    "starting a new worker" if restarts <= max_restarts else "giving up",
                )
                if restarts > max_restarts:
                    raise PoolError(
                        f"worker {slot.index} exited with code {slot.process.exitcode}; "
                        f"{restarts - 1} workers were replaced already (limit {max_restarts})"
                    )
                if lost:
                    pending.appendleft(lost)
                if pending:
                    start(slot.index)
    finally:
        for slot in slots.values():
            if slot.process.is_alive():
                slot.process.terminate()
        for slot in slots.values():
            slot.process.join(timeout=5)
            if slot.process.is_alive():
                slot.process.kill()
                slot.process.join()
            slot.conn.close()

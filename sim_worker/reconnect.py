"""Episodes that survive a restarted action server or supervisor.

A service that goes away mid-episode takes the episode's state with it (the action server's
per-episode policy state, the supervisor's session), so the worker cannot carry on where it
was. It discards the partial episode, waits with backoff for the services to answer again, for
at most `reconnect_s` since the first failure, and runs the episode again from its start: a new
Reset of the environment and of the frozen policy with the same seed, and a new Supervise
stream (EpisodeStart re-registers the episode). Only the finished attempt is recorded.
"""

from __future__ import annotations

import logging
import time

import grpc

from services.action_server.client import ActionServerError
from sim_worker.supervision import SupervisorError

log = logging.getLogger(__name__)

#: Codes of a lost or restarting action server; other codes are the caller's bug and raise at once.
_LOST = (grpc.StatusCode.UNAVAILABLE, grpc.StatusCode.DEADLINE_EXCEEDED, grpc.StatusCode.CANCELLED)


def service_lost(exc: BaseException) -> bool:
    """True when `exc` says a service went away (or restarted and forgot the episode)."""
    if isinstance(exc, SupervisorError):
        return True
    if isinstance(exc, ActionServerError):
        # A restarted server answers Infer for an episode it never saw Reset with INVALID_ARGUMENT.
        return exc.code in _LOST or (exc.code is grpc.StatusCode.INVALID_ARGUMENT and "unknown episode" in exc.details)
    return False


def run_surviving(run, wait_for_services, reconnect_s: float, what: str, max_attempts: int = 10):
    """`run()` until it returns; after a `service_lost` failure, `wait_for_services(timeout_s)`
    (which raises when the services do not answer within `reconnect_s` of the failure) and
    `run()` again, at most `max_attempts` times in all; then the last failure is re-raised."""
    for attempt in range(1, max_attempts + 1):
        try:
            return run()
        except (ActionServerError, SupervisorError) as exc:
            if not service_lost(exc) or attempt == max_attempts:
                raise
            deadline = time.monotonic() + reconnect_s
            log.warning("%s: %s; waiting up to %.0f s for the services, then running it again", what, exc, reconnect_s)
            time.sleep(min(0.2 * 2 ** (attempt - 1), 2.0))  # backoff: a crash-looping service is not hammered
            wait_for_services(max(deadline - time.monotonic(), 0.1))
    raise AssertionError("unreachable")

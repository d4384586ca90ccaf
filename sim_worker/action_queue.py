"""The queue that hands out a chunked policy's actions one control step at a time.

It wraps any `agentic_exec.policy.PolicyBackend`: a backend in process, an action server
(`services.action_server.client.RemoteBackend`) or an adapter for another policy server.
"""

from __future__ import annotations

import time
from collections import deque

import numpy as np

from agentic_exec.observation import Observation
from agentic_exec.policy import PolicyBackend


class ActionQueue:
    """Hands out the rows of action chunks in order; asks the policy when it runs dry.

    `drop()` discards queued actions, e.g. after a rollback: they were planned for a state
    the robot is no longer in.
    """

    def __init__(self, policy: PolicyBackend):
        self.policy = policy
        self._queue: deque[np.ndarray] = deque()
        self.infer_ms: list[float] = []

    def __len__(self) -> int:
        return len(self._queue)

    def next(self, obs: Observation) -> np.ndarray:
        if not self._queue:
            t0 = time.perf_counter()
            chunk = np.asarray(self.policy.infer(obs), dtype=np.float32)
            self.infer_ms.append((time.perf_counter() - t0) * 1e3)
            if chunk.ndim != 2 or len(chunk) == 0:
                raise ValueError(f"policy returned actions of shape {chunk.shape}; expected [chunk, action_dim]")
            self._queue.extend(chunk)
        return self._queue.popleft()

    def drop(self) -> int:
        """Discard queued actions; returns how many were dropped."""
        n = len(self._queue)
        self._queue.clear()
        return n

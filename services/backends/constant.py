"""ConstantBackend: a deterministic stand-in policy for tests and benchmarks.

It is NOT a policy: it ignores what it sees and returns the same action chunk every step.
It exists so the action-server plumbing (tensor codec, validation, streaming, shutdown) can
be exercised and timed without a model. Asking it for cameras makes the server require and
decode images, so the image path is covered too; `delay_ms` stands in for model latency.
"""

from __future__ import annotations

import time

import numpy as np

from agentic_exec.observation import Observation
from services.action_server.backend import BackendError, BackendMetadata, PolicyBackend

CameraOption = str | dict[str, tuple[int, int]] | None


def parse_cameras(cameras: CameraOption) -> dict[str, tuple[int, int]]:
    """Parse a camera option: None/"" (state only), a dict name -> (height, width), or a
    string like "agentview:224x224,wrist:224x224". Raises ValueError on a malformed spec."""
    if not cameras:
        return {}
    if isinstance(cameras, dict):
        items = [(str(name), tuple(hw)) for name, hw in cameras.items()]
    else:
        items = []
        for entry in str(cameras).split(","):
            name, sep, size = entry.strip().partition(":")
            height, x, width = size.partition("x")
            if not (name and sep and x and height.isdigit() and width.isdigit()):
                raise ValueError(f"camera spec {entry.strip()!r} is not NAME:HEIGHTxWIDTH (e.g. agentview:224x224)")
            items.append((name, (int(height), int(width))))
    out: dict[str, tuple[int, int]] = {}
    for name, hw in items:
        if len(hw) != 2 or min(int(v) for v in hw) <= 0:
            raise ValueError(f"camera {name!r}: size {hw} must be two positive integers")
        if name in out:
            raise ValueError(f"camera {name!r} listed twice")
        out[name] = (int(hw[0]), int(hw[1]))
    return out


class ConstantBackend(PolicyBackend):
    """Test backend: every `infer` returns a float32 array of shape [chunk_size, action_dim]
    filled with `value` (a shared read-only array; copy it before changing it).

    Options: `action_dim` and `chunk_size` (positive), `cameras` (see parse_cameras) that the
    server then requires in each observation, `value` (finite), `delay_ms` (>= 0) slept inside
    `infer` to imitate a model. It keeps no per-episode state (the server tracks episodes), so
    it is safe to call from several threads.

    Batched: `infer_batch` sleeps `delay_ms` once for the whole batch (a model whose batch costs
    what one observation does, the ideal case of batching); `max_batch` (default 1: the server
    does not batch it unless told to) is its batch size for `--max-batch 0`.
    """

    VERSION = "1"

    def __init__(
        self,
        action_dim: int = 7,
        chunk_size: int = 1,
        cameras: CameraOption = None,
        value: float = 0.0,
        delay_ms: float = 0.0,
        max_batch: int = 1,
    ) -> None:
        if int(action_dim) <= 0 or int(chunk_size) <= 0:
            raise ValueError(f"action_dim and chunk_size must be positive, got {action_dim} and {chunk_size}")
        if not np.isfinite(float(value)):
            raise ValueError(f"value must be finite, got {value}")
        if float(delay_ms) < 0:
            raise ValueError(f"delay_ms must be >= 0, got {delay_ms}")
        if int(max_batch) < 1:
            raise ValueError(f"max_batch must be >= 1, got {max_batch}")
        self.max_batch = int(max_batch)
        self._cameras = parse_cameras(cameras)
        self._delay_s = float(delay_ms) / 1000.0
        self._actions = np.full((int(chunk_size), int(action_dim)), float(value), dtype=np.float32)
        self._actions.setflags(write=False)
        self._meta = BackendMetadata(
            backend="constant",
            version=self.VERSION,
            action_dim=int(action_dim),
            chunk_size=int(chunk_size),
            cameras=dict(self._cameras),
            description="Test backend: returns the same action chunk every step, whatever it observes.",
            settings={
                "value": repr(float(value)),
                "delay_ms": repr(float(delay_ms)),
                "cameras": ",".join(f"{n}:{h}x{w}" for n, (h, w) in self._cameras.items()),
            },
        )

    def metadata(self) -> BackendMetadata:
        return self._meta

    def reset(self, episode_id: str, task_id: str, seed: int = 0) -> None:
        if not episode_id:
            raise BackendError("episode_id is empty")

    def infer(self, obs: Observation) -> np.ndarray:
        self._check(obs)
        if self._delay_s:
            time.sleep(self._delay_s)
        return self._actions

    def infer_batch(self, observations) -> list[np.ndarray | Exception]:
        out: list[np.ndarray | Exception] = []
        for obs in observations:
            try:
                self._check(obs)
                out.append(self._actions)
            except BackendError as exc:
                out.append(exc)
        if self._delay_s:
            time.sleep(self._delay_s)
        return out

    def _check(self, obs: Observation) -> None:
        missing = sorted(set(self._cameras) - set(obs.images))
        if missing:
            # The server checks this already; repeated for in-process callers.
            raise BackendError(f"observation lacks cameras {missing}")

"""`openvla`: an OpenVLA REST server (`vla-scripts/deploy.py`) as a PolicyBackend, unchanged.

The protocol is deploy.py's: `POST /act` with a JSON body whose numpy arrays are encoded by the
`json-numpy` package, `{image: uint8 HWC, instruction: str, unnorm_key: str}`; the reply is one
7-D action (json-numpy array). On any failure the server logs the traceback and answers HTTP
200 with the JSON string "error": that is raised as RemotePolicyError, never taken as an action.
There is no health route: readiness is a cheap `GET /act` (FastAPI answers 405) with a deadline.

The client does what OpenVLA's LIBERO evaluator (`experiments/robot/libero/run_libero_eval.py`)
does around the model:
- the image: agentview only, already turned 180 degrees by our env (so not turned again), JPEG
  round trip, Lanczos resize to 224, and the centre crop of 0.9 of the area when the checkpoint
  was trained with image augmentation (`center_crop`, on by default as in the evaluator);
- `unnorm_key`: the suite name (`libero_spatial`, ...) unless the option sets one;
- the action: the gripper [0, 1] is mapped to [-1, +1], binarised and inverted
  (`services.adapters.state.openvla_to_libero`); one action per call (chunk_size 1).
"""

from __future__ import annotations

import http.client
import logging
import threading

import numpy as np
from pydantic import Field

from agentic_exec.config import Config
from agentic_exec.contract import ACTION_DIM, BackendMetadata
from agentic_exec.observation import Observation
from agentic_exec.policy import BackendError, PolicyBackend
from services.adapters import RemotePolicyError
from services.adapters.images import openvla_image
from services.adapters.remote import Episodes, quote, require, split_address, wait_for_http
from services.adapters.state import openvla_to_libero

log = logging.getLogger(__name__)

#: OpenVLA's LIBERO evaluator renders 256 x 256 and resizes to the model's 224 x 224.
RENDER_SIZE, MODEL_SIZE = 256, 224


class OpenVLASettings(Config):
    """Options of the `openvla` backend (`--option KEY=VALUE`, or `openvla://HOST:PORT?KEY=VALUE`)."""

    url: str = Field(min_length=1)
    """Server address: HOST:PORT or http://HOST:PORT."""
    unnorm_key: str | None = None
    """Dataset statistics to un-normalise with; None: the suite of the episode's task (e.g. libero_spatial)."""
    center_crop: bool = True
    """Centre crop of 0.9 of the area: on for checkpoints trained with image augmentation (the LIBERO fine-tunes)."""
    resize: int = Field(default=MODEL_SIZE, ge=1)
    """Side of the square image sent."""
    render_size: int = Field(default=RENDER_SIZE, ge=1)
    """Side of the square camera image asked of the env."""
    timeout_s: float = Field(default=10.0, gt=0)
    """Deadline of each request, seconds."""
    ready_timeout_s: float | None = Field(default=None, gt=0)
    """How long to wait for the server to answer HTTP at start-up, seconds; None: 3 x timeout_s."""
    name: str = Field(default="openvla", min_length=1)
    """Backend name reported in metadata (episode records, the live page, reference libraries)."""


def openvla_request(obs: Observation, unnorm_key: str | None, size: int = MODEL_SIZE, crop: bool = True) -> dict:
    """The body OpenVLA's LIBERO evaluator sends for `obs` (module docstring)."""
    if "agentview" not in obs.images:
        raise BackendError(f"openvla needs camera agentview; observation has {sorted(obs.images)}")
    return {
        "image": openvla_image(obs.images["agentview"], size, crop),
        "instruction": str(obs.instruction),
        "unnorm_key": unnorm_key or obs.task_id.partition("/")[0],
    }


def action_of(reply, url: str) -> np.ndarray:
    """A decoded /act reply as float32 [1, 7] in LIBERO's gripper convention; RemotePolicyError
    for the "error" string or anything else that is not one 7-D action."""
    if isinstance(reply, str):
        raise RemotePolicyError(
            f"OpenVLA server at {url} answered {reply!r}: it failed on this request (its log has the traceback; "
            "a wrong unnorm_key is the usual cause)"
        )
    action = np.asarray(reply)
    if action.dtype.kind not in "fiu" or action.size != ACTION_DIM or action.ndim > 2:
        raise RemotePolicyError(f"OpenVLA server at {url} replied {action.dtype} {action.shape}; expected 7 numbers")
    action = openvla_to_libero(action.reshape(ACTION_DIM)).astype(np.float32)
    if not np.all(np.isfinite(action)):
        raise RemotePolicyError(f"OpenVLA server at {url} replied non-finite actions")
    return action[None, :]


class OpenVLABackend(PolicyBackend):
    """The `openvla` backend: one kept-alive HTTP connection, used by one call at a time.

    A request that fails because the server closed an idle connection is sent once more on a
    fresh one (the server is stateless, so that is safe); every other failure raises."""

    #: The server does not batch: OpenVLA's deploy.py answers one image per POST /act, one
    #: request at a time (PolicyBackend.max_batch).
    max_batch = 1

    def __init__(self, **options) -> None:
        require("json_numpy", "json-numpy")
        self.settings = OpenVLASettings(**options)
        _, self.host, self.port = split_address(self.settings.url, ("http",), 8000)
        self.url = f"http://{self.host}:{self.port}"
        self._episodes = Episodes(self.settings.name)
        self._lock = threading.Lock()
        self._connection: http.client.HTTPConnection | None = None
        ready_s = self.settings.ready_timeout_s or 3 * self.settings.timeout_s
        wait_for_http("OpenVLA server", self.host, self.port, "/act", ready_s)

    def metadata(self) -> BackendMetadata:
        size = (self.settings.render_size, self.settings.render_size)
        key = self.settings.unnorm_key or "the suite name"
        return BackendMetadata(
            backend=self.settings.name,
            version="remote",
            chunk_size=1,
            cameras={"agentview": size},
            description=(
                f"OpenVLA server at {self.url} (POST /act, json-numpy); unnorm_key {key}, "
                f"center_crop {self.settings.center_crop}"
            ),
            settings={
                "url": self.url,
                "unnorm_key": self.settings.unnorm_key or "",
                "center_crop": str(self.settings.center_crop).lower(),
                "resize": str(self.settings.resize),
                "render_size": str(self.settings.render_size),
            },
        )

    def reset(self, episode_id: str, task_id: str, seed: int = 0) -> None:
        self._episodes.start(episode_id, task_id)

    def infer(self, obs: Observation) -> np.ndarray:
        import json_numpy

        self._episodes.check(obs.episode_id, obs.task_id)
        body = json_numpy.dumps(
            openvla_request(obs, self.settings.unnorm_key, self.settings.resize, self.settings.center_crop)
        )
        with self._lock:
            status, payload = self._post(body.encode())
        if status != 200:
            raise RemotePolicyError(f"OpenVLA server at {self.url} answered HTTP {status}: {quote(payload)}")
        try:
            reply = json_numpy.loads(payload)
        except ValueError as exc:
            raise RemotePolicyError(f"OpenVLA server at {self.url} replied something not JSON: {exc}") from None
        return action_of(reply, self.url)

    def _post(self, body: bytes) -> tuple[int, bytes]:
        headers = {"Content-Type": "application/json"}
        for attempt in (0, 1):
            fresh = self._connection is None
            if fresh:
                self._connection = http.client.HTTPConnection(self.host, self.port, timeout=self.settings.timeout_s)
            try:
                self._connection.request("POST", "/act", body=body, headers=headers)
                response = self._connection.getresponse()
                return response.status, response.read()
            except (http.client.RemoteDisconnected, BrokenPipeError, ConnectionResetError) as exc:
                self._drop()
                if fresh or attempt:  # not a stale kept-alive connection: the server is gone
                    raise RemotePolicyError(f"OpenVLA server at {self.url}: {type(exc).__name__}: {exc}") from None
            except TimeoutError:
                self._drop()
                raise RemotePolicyError(
                    f"OpenVLA server at {self.url}: no reply within {self.settings.timeout_s:g} s"
                ) from None
            except (OSError, http.client.HTTPException) as exc:
                self._drop()
                raise RemotePolicyError(f"OpenVLA server at {self.url}: {type(exc).__name__}: {exc}") from None
        raise AssertionError("unreachable")

    def _drop(self) -> None:
        connection, self._connection = self._connection, None
        if connection is not None:
            connection.close()

    def close(self) -> None:
        with self._lock:
            self._drop()

"""`openpi`: an openpi policy server (`scripts/serve_policy.py`) as a PolicyBackend, unchanged.

The protocol is openpi's websocket one, spoken through the `openpi-client` package itself
(`WebsocketClientPolicy`, msgpack with its numpy extension):

- on connect the server sends one metadata frame (a dict; `replan_steps` is read from it when
  the adapter's option is not set);
- each request is a dict built by `openpi_request` the way `examples/libero/main.py` builds it:
  `observation/image` and `observation/wrist_image` (agentview and wrist, already turned 180
  degrees by our env, resized with padding to 224 x 224, uint8 HWC), `observation/state` (8
  floats: eef position, axis-angle of the eef quaternion, the two finger positions) and `prompt`;
- the reply's `actions` is a chunk [H, 7] (H = 10 for pi0.5, 50 for pi0) in LIBERO's own
  convention (gripper -1 open); the first `replan_steps` rows are executed before the policy is
  asked again, so that is this backend's `chunk_size`;
- a server error arrives as a text frame (the traceback) followed by close code 1011; it is
  raised as RemotePolicyError with the server's text, and the next call reconnects.

`GET /healthz` answering 200 is how readiness is checked, with a deadline, before connecting
(newer openpi clients would otherwise wait for a server forever).
"""

from __future__ import annotations

import contextlib
import logging
import socket
import threading

import numpy as np
from pydantic import Field

from agentic_exec.config import Config
from agentic_exec.contract import ACTION_DIM, BackendMetadata
from agentic_exec.observation import Observation
from agentic_exec.policy import BackendError, PolicyBackend
from services.adapters import RemotePolicyError
from services.adapters.images import resize_with_pad
from services.adapters.remote import Episodes, quote, require, split_address, wait_for_http
from services.adapters.state import libero_state

log = logging.getLogger(__name__)

#: openpi's LIBERO example: the env renders 256 x 256, the model sees 224 x 224 after padding.
RENDER_SIZE, MODEL_SIZE = 256, 224
DEFAULT_REPLAN_STEPS = 5


class OpenpiSettings(Config):
    """Options of the `openpi` backend (`--option KEY=VALUE`, or `openpi://HOST:PORT?KEY=VALUE`)."""

    url: str = Field(min_length=1)
    """Server address: HOST:PORT or ws://HOST:PORT (wss:// for TLS)."""
    replan_steps: int | None = Field(default=None, ge=1)
    """Actions of each chunk executed before asking again; None: the server metadata's replan_steps, else 5."""
    resize: int = Field(default=MODEL_SIZE, ge=1)
    """Side of the square images sent (resize with zero padding)."""
    render_size: int = Field(default=RENDER_SIZE, ge=1)
    """Side of the square camera images asked of the env."""
    timeout_s: float = Field(default=10.0, gt=0)
    """Deadline of each inference, seconds (raise it for a server that compiles on its first call)."""
    ready_timeout_s: float | None = Field(default=None, gt=0)
    """How long to wait for GET /healthz to answer at start-up, seconds; None: 3 x timeout_s."""
    api_key: str | None = None
    """Sent as `Authorization: Api-Key ...` when set."""
    name: str = Field(default="openpi", min_length=1)
    """Backend name reported in metadata (episode records, the live page, reference libraries)."""


def openpi_request(obs: Observation, size: int = MODEL_SIZE) -> dict:
    """The request openpi's LIBERO example sends for `obs` (module docstring). `obs.images` must
    hold "agentview" and "wrist", already rotated as the evaluator rotates them."""
    missing = {"agentview", "wrist"} - set(obs.images)
    if missing:
        raise BackendError(f"openpi needs cameras agentview and wrist; observation lacks {sorted(missing)}")
    return {
        "observation/image": resize_with_pad(obs.images["agentview"], size, size),
        "observation/wrist_image": resize_with_pad(obs.images["wrist"], size, size),
        "observation/state": libero_state(obs.state),
        "prompt": str(obs.instruction),
    }


def chunk_of(reply, replan_steps: int, url: str) -> np.ndarray:
    """The first `replan_steps` rows of the reply's `actions` as float32 [replan_steps, 7];
    RemotePolicyError for a reply that is not such a chunk."""
    if not isinstance(reply, dict) or "actions" not in reply:
        keys = sorted(reply) if isinstance(reply, dict) else type(reply).__name__
        raise RemotePolicyError(f"openpi server at {url} replied without 'actions' (got {keys})")
    actions = np.asarray(reply["actions"])
    if actions.ndim != 2 or actions.shape[1] != ACTION_DIM or actions.dtype.kind not in "fiu":
        raise RemotePolicyError(
            f"openpi server at {url} replied actions {actions.dtype} {actions.shape}; expected [H, {ACTION_DIM}]"
        )
    if len(actions) < replan_steps:
        raise RemotePolicyError(
            f"openpi server at {url} replied a chunk of {len(actions)} actions, fewer than replan_steps={replan_steps}"
        )
    chunk = actions[:replan_steps].astype(np.float32)
    if not np.all(np.isfinite(chunk)):
        raise RemotePolicyError(f"openpi server at {url} replied non-finite actions")
    return chunk


class OpenpiBackend(PolicyBackend):
    """The `openpi` backend: one websocket connection to one server, used by one call at a time.

    Thread-safe; episodes are bookkeeping only (openpi servers keep no per-episode state)."""

    #: The server does not batch: openpi's websocket protocol takes one observation per request
    #: (its `infer_batch` is an open pull request, not in the released client), so an action
    #: server in front of it answers calls one by one (PolicyBackend.max_batch).
    max_batch = 1

    def __init__(self, **options) -> None:
        require("openpi_client", "openpi-client")
        self.settings = OpenpiSettings(**options)
        scheme, self.host, self.port = split_address(self.settings.url, ("ws", "wss"), 8000)
        self.url = f"{scheme}://{self.host}:{self.port}"
        self._episodes = Episodes(self.settings.name)
        self._lock = threading.Lock()
        self._client = self._connect(self.settings.ready_timeout_s or 3 * self.settings.timeout_s)
        self.server_metadata = dict(self._client.get_server_metadata() or {})
        self.replan_steps = int(self.settings.replan_steps or self.server_metadata.get("replan_steps", 0) or 0)
        self.replan_steps = self.replan_steps or DEFAULT_REPLAN_STEPS

    def _connect(self, ready_timeout_s: float):
        from openpi_client.websocket_client_policy import WebsocketClientPolicy

        if not self.url.startswith("wss"):  # /healthz over plain HTTP; TLS servers go straight to the handshake
            wait_for_http("openpi server", self.host, self.port, "/healthz", ready_timeout_s)
        try:
            return WebsocketClientPolicy(host=self.url, api_key=self.settings.api_key)
        except Exception as exc:  # websockets' handshake and socket errors
            problem = f"{type(exc).__name__}: {exc}"
            raise RemotePolicyError(f"openpi server at {self.url}: connecting failed: {problem}") from exc

    def metadata(self) -> BackendMetadata:
        size = (self.settings.render_size, self.settings.render_size)
        keys = ", ".join(sorted(map(str, self.server_metadata))) or "none"
        return BackendMetadata(
            backend=self.settings.name,
            version=str(self.server_metadata.get("version", "remote")),
            chunk_size=self.replan_steps,
            cameras={"agentview": size, "wrist": size},
            description=(
                f"openpi policy server at {self.url} (websocket, msgpack); executes the first {self.replan_steps} "
                f"actions of each chunk; server metadata keys: {keys}"
            ),
            settings={
                "url": self.url,
                "replan_steps": str(self.replan_steps),
                "resize": str(self.settings.resize),
                "render_size": str(self.settings.render_size),
            },
        )

    def reset(self, episode_id: str, task_id: str, seed: int = 0) -> None:
        self._episodes.start(episode_id, task_id)

    def infer(self, obs: Observation) -> np.ndarray:
        self._episodes.check(obs.episode_id, obs.task_id)
        request = openpi_request(obs, self.settings.resize)
        with self._lock:
            reply = self._call(request)
        return chunk_of(reply, self.replan_steps, self.url)

    def _call(self, request: dict):
        """One round trip under the deadline; any failure drops the connection (the next call
        reconnects) and raises RemotePolicyError."""
        from websockets.exceptions import ConnectionClosed

        if self._client is None:
            self._client = self._connect(self.settings.timeout_s)
        client, expired = self._client, threading.Event()

        def expire():
            # Shut the socket down rather than close() the websocket: a graceful close waits for
            # the silent server's close frame (close_timeout) while receive stays blocked.
            expired.set()
            with contextlib.suppress(OSError):
                client._ws.socket.shutdown(socket.SHUT_RDWR)

        timer = threading.Timer(self.settings.timeout_s, expire)
        timer.daemon = True
        timer.start()
        try:
            reply = client.infer(request)
            if expired.is_set():  # answered while the deadline shut the socket down: too late all the same
                raise ConnectionClosed(None, None)
            return reply
        except ConnectionClosed as exc:
            self._drop()
            if expired.is_set():
                raise RemotePolicyError(
                    f"openpi server at {self.url}: no reply within {self.settings.timeout_s:g} s"
                ) from None
            raise RemotePolicyError(f"openpi server at {self.url} closed the connection: {_close_text(exc)}") from None
        except RuntimeError as exc:  # the client's report of a text (error) frame
            self._drop()
            text = str(exc).removeprefix("Error in inference server:").strip()
            log.error("openpi server at %s failed:\n%s", self.url, text)
            raise RemotePolicyError(f"openpi server at {self.url} failed: {_last_line(text)}", quote(text)) from None
        except OSError as exc:
            self._drop()
            raise RemotePolicyError(f"openpi server at {self.url}: {type(exc).__name__}: {exc}") from None
        finally:
            timer.cancel()

    def _drop(self) -> None:
        client, self._client = self._client, None
        if client is not None:
            try:
                client._ws.close()
            except Exception:  # already closed or broken: nothing left to release
                log.debug("closing openpi connection failed", exc_info=True)

    def close(self) -> None:
        with self._lock:
            self._drop()


def _last_line(text: str) -> str:
    """The last non-empty line of a traceback: the exception the server raised."""
    lines = [line.strip() for line in text.splitlines() if line.strip()]
    return lines[-1] if lines else "(no message)"


def _close_text(exc) -> str:
    frame = exc.rcvd or exc.sent
    if frame is None:
        return "no close frame"
    return f"code {int(frame.code)}" + (f" ({frame.reason})" if frame.reason else "")

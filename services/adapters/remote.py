"""What the network adapters share: address normalisation, waiting for a server to answer
HTTP, and the bookkeeping of a `PolicyBackend` that forwards to one remote model.

Kept free of any one protocol so the openpi (websocket) and OpenVLA (REST) adapters read alike.
"""

from __future__ import annotations

import http.client
import logging
import time
from urllib.parse import urlsplit

from agentic_exec.policy import BackendError, EpisodeTable
from services.adapters import RemotePolicyError

log = logging.getLogger(__name__)

#: Reply bodies quoted in error messages are cut to this many characters (tracebacks are long).
MAX_QUOTED = 2000


def require(module: str, package: str) -> None:
    """Import `module` or raise BackendError saying which package (the `adapters` extra) is missing."""
    import importlib

    try:
        importlib.import_module(module)
    except ImportError as exc:
        raise BackendError(
            f"{package} is not installed ({exc}); install the adapters extra: pip install 'agentic-exec[adapters]' "
            "(openpi-client with --no-deps, see the Makefile)"
        ) from None


def split_address(url: str, schemes: tuple[str, ...], default_port: int) -> tuple[str, str, int]:
    """`url` ("host:port", "scheme://host:port[/]") -> (scheme, host, port), the scheme being
    the first of `schemes` when the url has none. Raises ValueError for another scheme, a path
    or a bad port."""
    text = url if "://" in url else f"{schemes[0]}://{url}"
    parts = urlsplit(text)
    if parts.scheme not in schemes:
        raise ValueError(f"address {url!r}: scheme must be one of {', '.join(schemes)}")
    if parts.path not in ("", "/") or parts.query:
        raise ValueError(f"address {url!r}: give host:port only (no path or query)")
    try:
        port = parts.port or default_port
    except ValueError as exc:
        raise ValueError(f"address {url!r}: {exc}") from None
    if not parts.hostname:
        raise ValueError(f"address {url!r}: no host")
    return parts.scheme, parts.hostname, port


def quote(text: str | bytes) -> str:
    """A server's error text for our message: decoded, stripped, the end kept when too long."""
    if isinstance(text, bytes):
        text = text.decode("utf-8", errors="replace")
    text = text.strip()
    return text if len(text) <= MAX_QUOTED else "..." + text[-MAX_QUOTED:]


def wait_for_http(
    name: str, host: str, port: int, path: str, timeout_s: float, ready=lambda status: status < 500
) -> int:
    """GET `path` until the server answers with a status `ready` accepts; returns that status.

    Each try has a deadline; refused connections and 5xx answers are retried until `timeout_s`
    has passed, then RemotePolicyError names the server and the last failure."""
    deadline = time.monotonic() + timeout_s
    last = "no answer"
    while True:
        remaining = deadline - time.monotonic()
        connection = http.client.HTTPConnection(host, port, timeout=max(min(remaining, 5.0), 0.05))
        try:
            connection.request("GET", path)
            response = connection.getresponse()
            response.read()
            if ready(response.status):
                return response.status
            last = f"HTTP {response.status} on GET {path}"
        except (OSError, http.client.HTTPException) as exc:
            last = f"{type(exc).__name__}: {exc}"
        finally:
            connection.close()
        if time.monotonic() + 0.1 > deadline:
            raise RemotePolicyError(f"{name} at {host}:{port} is unreachable after {timeout_s:g} s ({last})")
        time.sleep(0.1)


class Episodes:
    """Episodes announced with `reset`, for an adapter whose server keeps no per-episode state
    (openpi and OpenVLA servers do not): `check` refuses an infer for an unknown episode, as
    every backend must, with the adapter's name in the message."""

    def __init__(self, name: str) -> None:
        self.name = name
        self._table: EpisodeTable[None] = EpisodeTable()

    def start(self, episode_id: str, task_id: str) -> None:
        try:
            self._table.start(episode_id, task_id)
        except BackendError as exc:
            raise BackendError(f"{self.name}: {exc}") from None

    def check(self, episode_id: str, task_id: str) -> None:
        try:
            self._table.get(episode_id, task_id)
        except BackendError as exc:
            raise BackendError(f"{self.name}: {exc}") from None

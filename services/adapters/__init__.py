"""Adapters: policy servers people already run, as `agentic_exec.policy.PolicyBackend`s.

One flag picks the policy for every command that runs episodes; `backend_for_target` is the
one place its value is parsed:

    host:port                   our own ActionServer (gRPC), services.action_server.client.RemoteBackend
    openpi://HOST:PORT          an openpi websocket policy server (services.adapters.openpi)
    openvla://HOST:PORT         an OpenVLA `vla-scripts/deploy.py` REST server (services.adapters.openvla)
    lerobot:///path/or/hub-id   a LeRobot pretrained policy loaded in this process (services.adapters.lerobot)

A query string sets adapter options, e.g. `openpi://gpu1:8000?replan_steps=10`; the same
options are `--option KEY=VALUE` of `agentic-exec serve --backend openpi|openvla|lerobot`,
which re-exposes any of them as a standard ActionServer. Each adapter's settings are a
`agentic_exec.config.Config` model in its module.

A failure of the remote server (an error frame, an "error" reply, a closed connection, no
reply before the deadline, an unreachable host) raises `RemotePolicyError` with the server's
message: never an action.
"""

from __future__ import annotations

from typing import Any
from urllib.parse import parse_qsl

from agentic_exec.policy import PolicyBackend

__all__ = ["SCHEMES", "RemotePolicyError", "backend_for_target", "parse_target"]

#: URL scheme -> (registry name of the backend, the option its address fills).
SCHEMES: dict[str, tuple[str, str]] = {
    "openpi": ("openpi", "url"),
    "openvla": ("openvla", "url"),
    "lerobot": ("lerobot", "path"),
}
#: Schemes refused on purpose, with the reason given to the user.
REFUSED = {
    "lerobot+grpc": "LeRobot's async inference server exchanges pickled Python objects, so a client that talks to "
    "it runs whatever code the server sends (remote code execution); it is not supported. Load the checkpoint "
    "in process with lerobot:///path/to/checkpoint, or serve it with `agentic-exec serve --backend lerobot`.",
}


class RemotePolicyError(RuntimeError):
    """A policy server failed or could not be reached; the message names the server and carries
    its own error text (`server_message` keeps all of it, e.g. a full traceback). Raised instead
    of returning an action."""

    def __init__(self, message: str, server_message: str = "") -> None:
        super().__init__(message)
        self.server_message = server_message


def parse_target(target: str) -> tuple[str | None, dict[str, Any]]:
    """`--policy-server` value -> (backend name, options), or (None, {}) for a plain
    host:port of our own ActionServer. Raises ValueError for an unknown or refused scheme, or an
    empty address."""
    from services.action_server.cli import parse_option_value

    scheme, sep, rest = target.partition("://")
    if not sep:
        return None, {}
    if scheme in REFUSED:
        raise ValueError(f"--policy-server {target}: {REFUSED[scheme]}")
    if scheme not in SCHEMES:
        known = ", ".join(f"{s}://" for s in SCHEMES)
        raise ValueError(f"--policy-server {target}: unknown scheme {scheme!r}; use HOST:PORT (gRPC) or one of {known}")
    address, _, query = rest.partition("?")
    if not address:
        raise ValueError(f"--policy-server {target}: no address after {scheme}://")
    backend, address_option = SCHEMES[scheme]
    options: dict[str, Any] = {key: parse_option_value(value) for key, value in parse_qsl(query, strict_parsing=False)}
    if address_option in options:
        raise ValueError(f"--policy-server {target}: give the {address_option} before '?', not as an option")
    options[address_option] = address
    return backend, options


def backend_for_target(target: str, timeout_s: float = 10.0, ready_timeout_s: float | None = None) -> PolicyBackend:
    """Connect to (or load) the policy named by `target` (module docstring).

    `timeout_s` is the deadline of each call unless the target's options set `timeout_s`;
    `ready_timeout_s` how long our own ActionServer is waited for (default 3 x timeout_s). Raises
    ValueError for a malformed target, RemotePolicyError (or ActionServerError for gRPC) when
    the server cannot be reached."""
    backend, options = parse_target(target)
    if backend is None:
        from services.action_server.client import RemoteBackend

        return RemoteBackend(target, timeout_s=timeout_s, ready_timeout_s=ready_timeout_s)
    from services.action_server.backend import create_backend

    if backend != "lerobot":
        options.setdefault("timeout_s", timeout_s)
    return create_backend(backend, **options)

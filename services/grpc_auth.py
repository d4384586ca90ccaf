"""Bearer-token authentication of every agentic-exec gRPC server and client: one token for a
deployment, sent by clients in the call metadata (`authorization: Bearer <token>`) and checked by
a server interceptor in constant time.

Where the token comes from: a server's settings field `grpc_token`, else the deployment-wide
AGENTIC_EXEC_API_TOKEN (docker compose sets it from API_TOKEN); a client (`open_channel`) sends
AGENTIC_EXEC_API_TOKEN when it is set. A server without a token accepts every call, which
`TlsServerSettings.grpc_security` allows only on a loopback address or under mutual TLS.

What stays open: the standard health service (grpc.health.v1.Health), so that orchestrator
probes (kubelet's native gRPC probe, compose healthchecks) work without the secret. It reveals
only whether a service is SERVING. Everything else, server reflection included, needs the token.

A refused call ends with UNAUTHENTICATED, is counted (`TokenInterceptor.refused`, by reason;
the supervisor exports it in /metrics) and is logged with its method and peer, never with the
token it carried.
"""

from __future__ import annotations

import collections
import hmac
import logging
import os
import threading
from collections.abc import Mapping

import grpc

log = logging.getLogger(__name__)

#: The deployment's token: every server requires it, every client sends it.
TOKEN_ENV = "AGENTIC_EXEC_API_TOKEN"
#: Methods callable without the token (module docstring: why health stays open).
OPEN_PREFIX = "/grpc.health.v1.Health/"
#: Reasons a call is refused, the keys of `TokenInterceptor.refused`.
REFUSALS = ("missing", "wrong")


def deployment_token(environ: Mapping[str, str] | None = None) -> str | None:
    """AGENTIC_EXEC_API_TOKEN, surrounding blanks dropped; None when unset or blank."""
    env = os.environ if environ is None else environ
    return env.get(TOKEN_ENV, "").strip() or None


def _bearer(metadata) -> bytes | None:
    """The credential of the call's `authorization: Bearer <credential>` entry; None without one."""
    for key, value in metadata or ():
        if key != "authorization":
            continue
        text = value.decode("latin-1") if isinstance(value, bytes) else str(value)
        scheme, _, credential = text.strip().partition(" ")
        if scheme.lower() == "bearer":
            return credential.strip().encode("utf-8", "replace")
        return b""
    return None


def _refusing_handler(handler: grpc.RpcMethodHandler, method: str, reason: str, count) -> grpc.RpcMethodHandler:
    """A handler of the same kind as `handler` that ends every call with UNAUTHENTICATED."""

    def refuse(_request, context: grpc.ServicerContext):
        count(reason)
        log.warning("refused %s from %s: %s bearer token", method, context.peer(), reason)
        context.abort(grpc.StatusCode.UNAUTHENTICATED, f"{reason} bearer token")

    if handler.request_streaming and handler.response_streaming:
        return grpc.stream_stream_rpc_method_handler(refuse)
    if handler.request_streaming:
        return grpc.stream_unary_rpc_method_handler(refuse)
    if handler.response_streaming:
        return grpc.unary_stream_rpc_method_handler(refuse)
    return grpc.unary_unary_rpc_method_handler(refuse)


class TokenInterceptor(grpc.ServerInterceptor):
    """Lets a call through iff it carries `authorization: Bearer <token>` (health excepted);
    compares in constant time. `refused` counts the refusals by reason (REFUSALS)."""

    def __init__(self, token: str):
        if not token:
            raise ValueError("a TokenInterceptor needs a non-empty token")
        self._expected = token.encode()
        self._lock = threading.Lock()
        self.refused: dict[str, int] = dict.fromkeys(REFUSALS, 0)

    def _count(self, reason: str) -> None:
        with self._lock:
            self.refused[reason] += 1

    def intercept_service(self, continuation, handler_call_details):
        method = handler_call_details.method
        handler = continuation(handler_call_details)
        if handler is None or method.startswith(OPEN_PREFIX):
            return handler  # an unknown method is UNIMPLEMENTED, with or without a token
        given = _bearer(handler_call_details.invocation_metadata)
        if given is not None and hmac.compare_digest(given, self._expected):
            return handler
        return _refusing_handler(handler, method, "missing" if given is None else "wrong", self._count)


class _CallDetails(
    collections.namedtuple(
        "_CallDetails", ("method", "timeout", "metadata", "credentials", "wait_for_ready", "compression")
    ),
    grpc.ClientCallDetails,
):
    pass


class BearerTokenClient(
    grpc.UnaryUnaryClientInterceptor,
    grpc.UnaryStreamClientInterceptor,
    grpc.StreamUnaryClientInterceptor,
    grpc.StreamStreamClientInterceptor,
):
    """A channel interceptor that adds `authorization: Bearer <token>` to every call. (Call
    credentials would do the same but gRPC sends them over TLS only; the token must also work on
    plaintext channels inside a private network.)"""

    def __init__(self, token: str):
        self._entry = ("authorization", f"Bearer {token}")

    def _with_token(self, details: grpc.ClientCallDetails) -> _CallDetails:
        metadata = [m for m in (details.metadata or ()) if m[0] != "authorization"] + [self._entry]
        return _CallDetails(
            details.method,
            details.timeout,
            metadata,
            details.credentials,
            getattr(details, "wait_for_ready", None),
            getattr(details, "compression", None),
        )

    def intercept_unary_unary(self, continuation, client_call_details, request):
        return continuation(self._with_token(client_call_details), request)

    def intercept_unary_stream(self, continuation, client_call_details, request):
        return continuation(self._with_token(client_call_details), request)

    def intercept_stream_unary(self, continuation, client_call_details, request_iterator):
        return continuation(self._with_token(client_call_details), request_iterator)

    def intercept_stream_stream(self, continuation, client_call_details, request_iterator):
        return continuation(self._with_token(client_call_details), request_iterator)


def with_token(channel: grpc.Channel, token: str | None) -> grpc.Channel:
    """`channel` sending `token` with every call; `channel` itself when `token` is None or empty."""
    return grpc.intercept_channel(channel, BearerTokenClient(token)) if token else channel

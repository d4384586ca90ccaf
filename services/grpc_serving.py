"""What every agentic-exec gRPC server and client does the same way: standard health and
reflection services, binding with a clear error, optional TLS, and running until SIGTERM/SIGINT
with a graceful drain.

TLS. A server serves TLS when it has a certificate and key: its settings' tls_cert / tls_key
(`--tls-cert`, `--tls-key`), else AGENTIC_EXEC_TLS_CERT / AGENTIC_EXEC_TLS_KEY. With a client
CA as well (tls_client_ca, else AGENTIC_EXEC_TLS_CLIENT_CA) it requires client certificates
that CA signed (mutual TLS). A client (`open_channel`) speaks TLS when AGENTIC_EXEC_TLS_CA
names the CA bundle that signed the servers; it then presents AGENTIC_EXEC_TLS_CERT / _KEY when
both are set, for servers that require mutual TLS. AGENTIC_EXEC_TLS_SERVER_NAME overrides the
name checked against the server's certificate (a certificate issued for a service name,
reached through another address). A TLS server refuses plaintext clients and vice versa.

Authentication (services.grpc_auth). A server with a token (its settings' grpc_token, else
AGENTIC_EXEC_API_TOKEN) refuses every call but health checks that does not carry it; a client
sends AGENTIC_EXEC_API_TOKEN when it is set. A server bound beyond loopback must authenticate
its callers, by the token or by mutual TLS: without either it refuses to start
(`TlsServerSettings.grpc_security`).
"""

from __future__ import annotations

import ipaddress
import logging
import os
import signal
import threading
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated, ClassVar

import grpc
from grpc_health.v1 import health, health_pb2, health_pb2_grpc
from grpc_reflection.v1alpha import reflection
from pydantic import AfterValidator, SecretStr

from agentic_exec.config import Config
from services.grpc_auth import TOKEN_ENV, TokenInterceptor, deployment_token, with_token

log = logging.getLogger(__name__)

#: Largest message either end sends or accepts, bytes: two 224x224x3 uint8 images are ~300 KB,
#: so 64 MiB leaves room for many large cameras (and a policy checkpoint on the trainer's stream).
DEFAULT_MAX_MESSAGE_BYTES = 64 * 1024 * 1024


def server_options(max_message_bytes: int = DEFAULT_MAX_MESSAGE_BYTES) -> list[tuple[str, int]]:
    """Channel arguments every agentic-exec server takes: the message-size limits."""
    return [
        ("grpc.max_send_message_length", max_message_bytes),
        ("grpc.max_receive_message_length", max_message_bytes),
    ]


def channel_options(max_message_bytes: int = DEFAULT_MAX_MESSAGE_BYTES, max_backoff_s: float = 1.0) -> list:
    """Channel arguments every agentic-exec client takes: the same message-size limits, and quick
    reconnects (gRPC's default reconnect backoff starts at 1 s; a server that comes up a moment
    after the client should be found within the client's retry budget)."""
    return [
        *server_options(max_message_bytes),
        ("grpc.initial_reconnect_backoff_ms", 100),
        ("grpc.max_reconnect_backoff_ms", int(max(max_backoff_s, 0.1) * 1000)),
    ]


def _host(value: str) -> str:
    if not value.strip():
        raise ValueError("host is empty")
    return value.strip()


#: A settings field holding the interface to bind: surrounding blanks dropped, empty refused.
Host = Annotated[str, AfterValidator(_host)]


def format_address(host: str, port: int) -> str:
    """host:port, with IPv6 literals bracketed."""
    if ":" in host and not host.startswith("["):
        host = f"[{host}]"
    return f"{host}:{port}"


def add_standard_services(server: grpc.Server, service_name: str) -> health.HealthServicer:
    """Register grpc.health.v1 (SERVING for "" and `service_name`) and server reflection."""
    health_servicer = health.HealthServicer()
    health_pb2_grpc.add_HealthServicer_to_server(health_servicer, server)
    for service in ("", service_name):
        health_servicer.set(service, health_pb2.HealthCheckResponse.SERVING)
    reflection.enable_server_reflection((service_name, health.SERVICE_NAME, reflection.SERVICE_NAME), server)
    return health_servicer


def is_loopback(host: str) -> bool:
    """True for an address only this machine reaches (127.0.0.0/8, ::1, localhost)."""
    host = host.strip("[]")
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:  # a host name: it may resolve to anything
        return False


TLS_ENV = {
    "cert": "AGENTIC_EXEC_TLS_CERT",
    "key": "AGENTIC_EXEC_TLS_KEY",
    "ca": "AGENTIC_EXEC_TLS_CA",
    "client_ca": "AGENTIC_EXEC_TLS_CLIENT_CA",
    "server_name": "AGENTIC_EXEC_TLS_SERVER_NAME",
}


@dataclass(frozen=True)
class GrpcSecurity:
    """How a server authenticates: its TLS credentials (None: plaintext) and the token calls must
    carry (None: none), with the interceptor that checks it (`interceptors()`, `refused`)."""

    credentials: grpc.ServerCredentials | None
    token: str | None = field(repr=False)
    interceptor: TokenInterceptor | None = field(init=False, default=None)

    def __post_init__(self) -> None:
        object.__setattr__(self, "interceptor", TokenInterceptor(self.token) if self.token else None)

    def interceptors(self) -> list[grpc.ServerInterceptor]:
        return [self.interceptor] if self.interceptor is not None else []

    def refused(self) -> dict[str, int]:
        """Calls refused for their token so far, by reason (services.grpc_auth.REFUSALS)."""
        return dict(self.interceptor.refused) if self.interceptor is not None else {}


class TlsServerSettings(Config):
    """The TLS and token fields every server's settings carry (module docstring)."""

    #: Title of these fields' group in a CLI's --help, after the server's own options (settings_cli).
    cli_group: ClassVar[str] = (
        f"authentication (TLS also from AGENTIC_EXEC_TLS_* variables; the bearer token only from {TOKEN_ENV}; "
        "beyond loopback a token or mutual TLS is required)"
    )

    tls_cert: Path | None = None
    """PEM certificate chain of the gRPC server (TLS); None: AGENTIC_EXEC_TLS_CERT, else plaintext."""
    tls_key: Path | None = None
    """PEM private key of tls_cert; None: AGENTIC_EXEC_TLS_KEY."""
    tls_client_ca: Path | None = None
    """PEM CA bundle; clients must present a certificate it signed (mutual TLS); None: AGENTIC_EXEC_TLS_CLIENT_CA,
    else no client certificate is asked for."""

    grpc_token: SecretStr | None = None
    """Bearer token every gRPC call but health checks must carry; None: AGENTIC_EXEC_API_TOKEN, else none (allowed
    only on a loopback address or with mutual TLS). Set it through the environment, never on a command line."""

    def server_credentials(self, environ: Mapping[str, str] | None = None) -> grpc.ServerCredentials | None:
        return server_credentials(self.tls_cert, self.tls_key, self.tls_client_ca, environ)

    def grpc_security(self, environ: Mapping[str, str] | None = None) -> GrpcSecurity:
        """The server's TLS credentials and token (fields, else the environment). ValueError, one
        line, when it would bind beyond loopback and authenticate no caller: neither a token nor
        mutual TLS (plain TLS proves the server to its clients, not the clients to it)."""
        env = os.environ if environ is None else environ
        token = self.grpc_token.get_secret_value().strip() if self.grpc_token is not None else ""
        token = token or deployment_token(env)
        mutual = bool(self.tls_client_ca or env.get(TLS_ENV["client_ca"]))
        host = getattr(self, "host", "127.0.0.1")
        if not token and not mutual and not is_loopback(host):
            raise ValueError(
                f"host {host} is reachable beyond this machine, so its gRPC calls need a credential: set "
                f"{TOKEN_ENV} (or require mutual TLS with --tls-cert, --tls-key and --tls-client-ca, or bind 127.0.0.1)"
            )
        return GrpcSecurity(self.server_credentials(env), token)


def _read(path: str | Path, what: str) -> bytes:
    try:
        return Path(path).read_bytes()
    except OSError as exc:
        raise ValueError(f"cannot read the TLS {what} {path}: {exc.strerror or exc}") from exc


def server_credentials(
    cert: Path | None = None,
    key: Path | None = None,
    client_ca: Path | None = None,
    environ: Mapping[str, str] | None = None,
) -> grpc.ServerCredentials | None:
    """TLS credentials of a server from the given files, else the environment; None: plaintext.
    ValueError when only one of certificate and key is given or a file cannot be read."""
    env = os.environ if environ is None else environ
    cert = cert or env.get(TLS_ENV["cert"]) or None
    key = key or env.get(TLS_ENV["key"]) or None
    client_ca = client_ca or env.get(TLS_ENV["client_ca"]) or None
    if cert is None and key is None:
        if client_ca is not None:
            raise ValueError("a TLS client CA needs the server's own certificate and key (tls_cert, tls_key)")
        return None
    if cert is None or key is None:
        raise ValueError("TLS needs both a certificate and its key (tls_cert and tls_key)")
    root = _read(client_ca, "client CA") if client_ca is not None else None
    return grpc.ssl_server_credentials(
        [(_read(key, "key"), _read(cert, "certificate"))],
        root_certificates=root,
        require_client_auth=root is not None,
    )


def open_channel(target: str, options: list, environ: Mapping[str, str] | None = None) -> grpc.Channel:
    """A channel to `target` with `options`: TLS when AGENTIC_EXEC_TLS_CA is set (module
    docstring), else plaintext; every call carries AGENTIC_EXEC_API_TOKEN when it is set."""
    env = os.environ if environ is None else environ
    token = deployment_token(env)
    ca = env.get(TLS_ENV["ca"])
    if not ca:
        return with_token(grpc.insecure_channel(target, options=options), token)
    cert, key = env.get(TLS_ENV["cert"]), env.get(TLS_ENV["key"])
    credentials = grpc.ssl_channel_credentials(
        root_certificates=_read(ca, "CA"),
        private_key=_read(key, "key") if cert and key else None,
        certificate_chain=_read(cert, "certificate") if cert and key else None,
    )
    if name := env.get(TLS_ENV["server_name"]):
        options = [*options, ("grpc.ssl_target_name_override", name)]
    return with_token(grpc.secure_channel(target, credentials, options=options), token)


class RequestDecoding(grpc.ServerInterceptor):
    """Parses every request inside its handler instead of in grpcio, so that a message that does
    not parse is answered INVALID_ARGUMENT ("... does not parse") without a logged traceback, and
    ends a request stream as if the client had closed it. (grpcio 1.86 answers INTERNAL and, for
    a request stream, leaves the call open in its core: the server's stop() then never returns,
    so one corrupt message from anyone would hang every later shutdown.)"""

    def intercept_service(self, continuation, handler_call_details):
        handler = continuation(handler_call_details)
        if handler is None or handler.request_deserializer is None:
            return handler
        parse, name = handler.request_deserializer, handler_call_details.method

        def refuse(context: grpc.ServicerContext) -> None:
            context.set_code(grpc.StatusCode.INVALID_ARGUMENT)
            context.set_details(f"a request message of {name} does not parse")

        def parsed(raw, context):
            for data in raw:
                try:
                    request = parse(data)
                except Exception:  # DecodeError, or anything a broken message makes protobuf raise
                    refuse(context)
                    return
                yield request

        def one(data, context):
            try:
                return parse(data)
            except Exception:
                context.abort(grpc.StatusCode.INVALID_ARGUMENT, f"a request message of {name} does not parse")

        serialize = handler.response_serializer
        if handler.request_streaming and handler.response_streaming:
            behavior = handler.stream_stream
            return grpc.stream_stream_rpc_method_handler(lambda r, c: behavior(parsed(r, c), c), None, serialize)
        if handler.request_streaming:
            behavior = handler.stream_unary
            return grpc.stream_unary_rpc_method_handler(lambda r, c: behavior(parsed(r, c), c), None, serialize)
        if handler.response_streaming:
            behavior = handler.unary_stream
            return grpc.unary_stream_rpc_method_handler(lambda r, c: behavior(one(r, c), c), None, serialize)
        behavior = handler.unary_unary
        return grpc.unary_unary_rpc_method_handler(lambda r, c: behavior(one(r, c), c), None, serialize)


def new_server(max_workers: int, max_message_bytes: int, security: GrpcSecurity) -> grpc.Server:
    """A thread-pool gRPC server with the message-size limits (`server_options`), the token check
    of `security` (first: a stranger's call is refused before anything reads it) and
    `RequestDecoding`."""
    from concurrent import futures

    return grpc.server(
        futures.ThreadPoolExecutor(max_workers=max_workers),
        options=server_options(max_message_bytes),
        interceptors=[*security.interceptors(), RequestDecoding()],
    )


def bind(server: grpc.Server, host: str, port: int, credentials: grpc.ServerCredentials | None = None) -> int:
    """Bind host:port (0: a free port), with TLS when `credentials` are given, and return the
    port bound; RuntimeError when it cannot."""
    address = format_address(host, port)
    try:
        if credentials is not None:
            bound = server.add_secure_port(address, credentials)
        else:
            bound = server.add_insecure_port(address)
    except RuntimeError as exc:  # recent grpcio raises; older ones return 0
        raise RuntimeError(f"cannot bind {address}: {exc}") from exc
    if bound == 0:
        raise RuntimeError(f"cannot bind {address}")
    return bound


def run_until_signal(stop: Callable[[], None], grace_s: float) -> int:
    """Block until SIGTERM or SIGINT, then call `stop()` (which drains); returns exit code 0.

    Must be called from the main thread (signal handlers are installed there).
    """
    stopping = threading.Event()

    def _on_signal(signum: int, _frame) -> None:
        log.info("received %s; draining for up to %.1f s", signal.Signals(signum).name, grace_s)
        stopping.set()

    previous = {sig: signal.signal(sig, _on_signal) for sig in (signal.SIGTERM, signal.SIGINT)}
    try:
        while not stopping.wait(0.5):  # a timed wait keeps the main thread responsive to signals
            pass
    finally:
        for sig, handler in previous.items():  # a second signal during the drain ends the process
            signal.signal(sig, handler)
        stop()
    return 0

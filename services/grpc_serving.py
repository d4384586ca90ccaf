"""What every agentic-exec gRPC server does the same way: standard health and reflection
services, binding with a clear error, and running until SIGTERM/SIGINT with a graceful drain."""

from __future__ import annotations

import logging
import signal
import threading
from collections.abc import Callable
from typing import Annotated

import grpc
from grpc_health.v1 import health, health_pb2, health_pb2_grpc
from grpc_reflection.v1alpha import reflection
from pydantic import AfterValidator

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


def bind(server: grpc.Server, host: str, port: int) -> int:
    """Bind host:port (0: a free port) and return the port bound; RuntimeError when it cannot."""
    address = format_address(host, port)
    try:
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

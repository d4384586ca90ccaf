"""`agentic-exec health HOST:PORT [--service NAME]`: the gRPC health probe of every service
(docker compose healthchecks, `agentic-exec up`), so images need no grpc_health_probe binary.

Exit status 0 when the service answers SERVING, 1 otherwise (NOT_SERVING, unknown service,
unreachable within --timeout), 2 for bad arguments. TLS as every client: AGENTIC_EXEC_TLS_CA
(and _CERT/_KEY for mutual TLS) from the environment, or --tls-ca/--tls-cert/--tls-key. The
health service needs no token (services.grpc_auth: orchestrator probes have no secret); the
probe sends AGENTIC_EXEC_API_TOKEN all the same when it is set, as every client does.
"""

from __future__ import annotations

import argparse
import os
import sys


def check(target: str, service: str = "", timeout_s: float = 5.0) -> str:
    """The serving status name of `service` at `target` ("SERVING", "NOT_SERVING", ...), or a
    "UNAVAILABLE: ..." line when it does not answer within `timeout_s`."""
    import grpc
    from grpc_health.v1 import health_pb2, health_pb2_grpc

    from services.grpc_serving import channel_options, open_channel

    with open_channel(target, channel_options()) as channel:
        try:
            reply = health_pb2_grpc.HealthStub(channel).Check(
                health_pb2.HealthCheckRequest(service=service), timeout=timeout_s, wait_for_ready=True
            )
        except grpc.RpcError as exc:
            return f"{exc.code().name}: {exc.details()}"
    return health_pb2.HealthCheckResponse.ServingStatus.Name(reply.status)


def add_parser(subparsers) -> argparse.ArgumentParser:
    p = subparsers.add_parser(
        "health",
        help="probe a service's gRPC health (exit 0 when SERVING)",
        description="Ask the grpc.health.v1 service at HOST:PORT whether SERVICE is serving; exit 0 when it is, "
        "1 when not (or unreachable within --timeout). For healthchecks and scripts.",
    )
    p.add_argument("target", metavar="HOST:PORT")
    p.add_argument("--service", default="", help='service name, e.g. agentic_exec.v1.ActionServer ("": the server)')
    p.add_argument("--timeout", type=float, default=5.0, help="seconds to wait for an answer")
    p.add_argument("--tls-ca", help="CA bundle of the server's certificate (default: AGENTIC_EXEC_TLS_CA)")
    p.add_argument("--tls-cert", help="client certificate for mutual TLS (default: AGENTIC_EXEC_TLS_CERT)")
    p.add_argument("--tls-key", help="its key (default: AGENTIC_EXEC_TLS_KEY)")
    p.add_argument("--quiet", action="store_true", help="print nothing")
    return p


def run(args: argparse.Namespace) -> int:
    from services.grpc_serving import TLS_ENV

    if args.timeout <= 0:
        print("agentic-exec health: error: --timeout must be > 0", file=sys.stderr)
        return 2
    for flag, key in (("tls_ca", "ca"), ("tls_cert", "cert"), ("tls_key", "key")):
        if getattr(args, flag):
            os.environ[TLS_ENV[key]] = getattr(args, flag)  # this short-lived process's own client settings
    try:
        status = check(args.target, args.service, args.timeout)
    except ValueError as exc:  # unreadable TLS files
        print(f"agentic-exec health: error: {exc}", file=sys.stderr)
        return 2
    if not args.quiet:
        print(f"{args.target} {args.service or '(server)'}: {status}")
    return 0 if status == "SERVING" else 1

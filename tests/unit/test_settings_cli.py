"""Options derived from settings models: the options a user needs most come first in --help."""

from __future__ import annotations

import argparse

from agentic_exec.cli import build_parser
from services.supervisor.settings import SupervisorSettings


def _help(command: str) -> str:
    parser = build_parser()
    (sub,) = (a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    return sub.choices[command].format_help()


def test_server_options_come_before_the_inherited_tls_group():
    for command in ("supervise", "serve", "trainer"):
        text = _help(command).split("options:", 1)[1]  # the option list, not the usage line
        assert text.index("--port") < text.index("--tls-cert"), command
        assert text.index("--host") < text.index("--tls-cert"), command
        group = text.index("authentication (TLS")
        assert group < text.index("--tls-cert") and group < text.index("--tls-client-ca"), command
    usage = _help("supervise").split("\n\n")[0]
    assert usage.index("--policy") < usage.index("--tls-cert")


def test_every_field_still_has_one_option():
    parser = build_parser()
    args = parser.parse_args(["supervise", "--port", "0", "--tls-cert", "c.pem", "--policy", "threshold"])
    assert (args.port, str(args.tls_cert), args.policy) == (0, "c.pem", "threshold")
    flags = {f"--{n.replace('_', '-')}" for n in SupervisorSettings.model_fields} - {
        "--api-token",
        "--grpc-token",
        "--references-dir",
        "--grace-s",
    }
    text = _help("supervise")
    assert all(flag in text for flag in flags)


def test_no_secret_is_a_command_line_option():
    # A token on a command line is visible to every user of the machine (ps).
    for command in ("supervise", "serve", "trainer"):
        text = _help(command)
        assert "--tls-cert" in text and "--grpc-token" not in text and "--api-token" not in text, command

"""Security of the networked services: TLS on gRPC (a plaintext client is refused, mutual TLS
asks for a client certificate) and the REST token rule beyond loopback."""

from __future__ import annotations

import datetime
import ipaddress
import os
import subprocess
import sys
from pathlib import Path

import pytest
from cryptography import x509
from cryptography.hazmat.primitives import hashes, serialization
from cryptography.hazmat.primitives.asymmetric import ec
from cryptography.x509.oid import NameOID

from agentic_exec.processes import ROOT
from services.action_server.client import ActionClient, ActionServerError
from services.action_server.server import ServerConfig, start_server
from services.grpc_serving import TLS_ENV
from services.supervisor.settings import SupervisorSettings

pytestmark = pytest.mark.timeout(120)


def _self_signed(directory: Path, name: str) -> tuple[Path, Path]:
    """A self-signed certificate (its own CA) for localhost and 127.0.0.1: (cert.pem, key.pem)."""
    key = ec.generate_private_key(ec.SECP256R1())
    subject = x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, name)])
    now = datetime.datetime.now(datetime.UTC)
    cert = (
        x509.CertificateBuilder()
        .subject_name(subject)
        .issuer_name(subject)
        .public_key(key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(now - datetime.timedelta(minutes=5))
        .not_valid_after(now + datetime.timedelta(days=1))
        .add_extension(
            x509.SubjectAlternativeName([x509.DNSName("localhost"), x509.IPAddress(ipaddress.ip_address("127.0.0.1"))]),
            critical=False,
        )
        .add_extension(x509.BasicConstraints(ca=True, path_length=None), critical=True)
        .sign(key, hashes.SHA256())
    )
    cert_path, key_path = directory / f"{name}.crt", directory / f"{name}.key"
    cert_path.write_bytes(cert.public_bytes(serialization.Encoding.PEM))
    key_path.write_bytes(
        key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8, serialization.NoEncryption())
    )
    return cert_path, key_path


@pytest.fixture
def certs(tmp_path):
    return {"server": _self_signed(tmp_path, "server"), "client": _self_signed(tmp_path, "client")}


@pytest.fixture
def no_tls_env(monkeypatch):
    for var in TLS_ENV.values():
        monkeypatch.delenv(var, raising=False)
    return monkeypatch


def _ready(address: str) -> None:
    with ActionClient(address, timeout_s=1.0, retries=0) as client:
        client.wait_ready(timeout_s=2.0)
        assert client.metadata().backend == "constant"


def test_a_tls_server_refuses_plaintext_clients_and_serves_tls_ones(certs, no_tls_env):
    cert, key = certs["server"]
    server = start_server(ServerConfig(port=0, backend="constant", tls_cert=cert, tls_key=key))
    try:
        with pytest.raises(ActionServerError, match="not SERVING"):
            _ready(server.address)  # plaintext
        no_tls_env.setenv(TLS_ENV["ca"], str(cert))
        _ready(f"localhost:{server.port}")
        _ready(server.address)  # the certificate names 127.0.0.1 too
    finally:
        server.stop(0)


def test_mutual_tls_needs_a_client_certificate(certs, no_tls_env):
    cert, key = certs["server"]
    client_cert, client_key = certs["client"]
    server = start_server(
        ServerConfig(port=0, backend="constant", tls_cert=cert, tls_key=key, tls_client_ca=client_cert)
    )
    try:
        no_tls_env.setenv(TLS_ENV["ca"], str(cert))
        with pytest.raises(ActionServerError):
            _ready(server.address)  # TLS, but no client certificate
        no_tls_env.setenv(TLS_ENV["cert"], str(client_cert))
        no_tls_env.setenv(TLS_ENV["key"], str(client_key))
        _ready(server.address)
    finally:
        server.stop(0)


def test_tls_settings_from_the_environment_and_their_errors(certs, no_tls_env, tmp_path):
    cert, key = certs["server"]
    no_tls_env.setenv(TLS_ENV["cert"], str(cert))
    no_tls_env.setenv(TLS_ENV["key"], str(key))
    server = start_server(ServerConfig(port=0, backend="constant"))
    try:
        no_tls_env.delenv(TLS_ENV["cert"])
        no_tls_env.delenv(TLS_ENV["key"])
        with pytest.raises(ActionServerError):
            _ready(server.address)  # served TLS from the environment: plaintext is refused
    finally:
        server.stop(0)
    with pytest.raises(ValueError, match="both a certificate and its key"):
        start_server(ServerConfig(port=0, backend="constant", tls_cert=cert))
    with pytest.raises(ValueError, match="cannot read the TLS key"):
        start_server(ServerConfig(port=0, backend="constant", tls_cert=cert, tls_key=tmp_path / "missing.key"))


def test_the_rest_api_beyond_loopback_needs_a_token():
    for host in ("127.0.0.1", "::1", "localhost"):
        SupervisorSettings(host=host)
    with pytest.raises(ValueError, match="needs api_token"):
        SupervisorSettings(host="0.0.0.0")
    SupervisorSettings(host="0.0.0.0", api_token="t")
    SupervisorSettings(host="0.0.0.0", rest_port=None)
    assert SupervisorSettings.from_env({}, no_rest=True, host="0.0.0.0").rest_port is None


def test_supervise_beyond_loopback_without_a_token_refuses_to_start_with_a_clear_message():
    env = {k: v for k, v in os.environ.items() if not k.startswith("AGENTIC_EXEC_")}
    result = subprocess.run(
        [sys.executable, "-m", "agentic_exec.cli", "supervise", "--host", "0.0.0.0", "--port", "0", "--rest-port", "0"],
        capture_output=True,
        text=True,
        timeout=90,
        cwd=ROOT,
        env={**env, "PYTHONPATH": str(ROOT)},
    )
    assert result.returncode == 2
    assert "AGENTIC_EXEC_SUPERVISOR_API_TOKEN" in result.stderr and "Traceback" not in result.stderr

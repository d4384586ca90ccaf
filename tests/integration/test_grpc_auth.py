"""Bearer-token authentication of the three gRPC servers, with real servers on loopback and real
processes: a public bind without a credential is refused at start, a call without or with a
wrong token is UNAUTHENTICATED (counted, logged without the token), the token lets calls and the
project's own clients through, health stays open."""

from __future__ import annotations

import logging
import os
import subprocess
import sys
import urllib.request

import grpc
import pytest
from grpc_health.v1 import health_pb2, health_pb2_grpc
from grpc_reflection.v1alpha import reflection_pb2, reflection_pb2_grpc

from agentic_exec.processes import ROOT
from agentic_exec.v1 import (
    action_server_pb2,
    action_server_pb2_grpc,
    supervisor_pb2,
    supervisor_pb2_grpc,
    trainer_pb2,
    trainer_pb2_grpc,
)
from services.action_server.client import ActionClient
from services.action_server.server import ServerConfig, start_server
from services.grpc_auth import TOKEN_ENV, with_token
from services.grpc_serving import TLS_ENV
from services.health_probe import check
from services.supervisor.server import SupervisorSettings, start_supervisor
from trainer.client import TrainerClient
from trainer.server import start_trainer
from trainer.settings import TrainerSettings

pytestmark = pytest.mark.timeout(180)

TOKEN = "s3cret-deployment-token"


@pytest.fixture
def clean_env(monkeypatch):
    """No token or TLS variable from the caller's environment."""
    for var in (TOKEN_ENV, "AGENTIC_EXEC_SUPERVISOR_API_TOKEN", *TLS_ENV.values()):
        monkeypatch.delenv(var, raising=False)
    return monkeypatch


def _cli_env() -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if not k.startswith("AGENTIC_EXEC_")}
    return {**env, "PYTHONPATH": str(ROOT)}


@pytest.mark.parametrize(
    "args, env",
    [
        (["serve", "--backend", "constant", "--host", "0.0.0.0", "--port", "0"], {}),
        # the REST API has its own token here, so the refusal is the gRPC server's
        (
            ["supervise", "--host", "0.0.0.0", "--port", "0", "--rest-port", "0"],
            {"AGENTIC_EXEC_SUPERVISOR_API_TOKEN": "r"},
        ),
        (["trainer", "--host", "0.0.0.0", "--port", "0", "--checkpoint-dir", "{tmp}"], {}),
    ],
    ids=["action-server", "supervisor", "trainer"],
)
def test_a_public_bind_without_a_credential_refuses_to_start_with_one_clear_line(args, env, tmp_path):
    args = [a.replace("{tmp}", str(tmp_path / "ckpt")) for a in args]
    result = subprocess.run(
        [sys.executable, "-m", "agentic_exec.cli", *args],
        capture_output=True,
        text=True,
        timeout=120,
        cwd=ROOT,
        env={**_cli_env(), **env},
    )
    assert result.returncode == 2, result.stderr
    errors = [line for line in result.stderr.splitlines() if "error:" in line]
    assert len(errors) == 1 and "Traceback" not in result.stderr, result.stderr
    assert TOKEN_ENV in errors[0] and "--tls-client-ca" in errors[0] and "0.0.0.0" in errors[0]
    assert not (tmp_path / "ckpt").exists()  # refused before the trainer wrote anything


def test_a_public_bind_is_allowed_with_a_token_or_mutual_tls_and_loopback_stays_open(clean_env, tmp_path):
    for host in ("127.0.0.1", "::1", "localhost"):
        assert ServerConfig(host=host, backend="constant").grpc_security().token is None
    public = ServerConfig(host="0.0.0.0", backend="constant")
    with pytest.raises(ValueError, match=TOKEN_ENV):
        public.grpc_security()
    assert public.grpc_security({TOKEN_ENV: TOKEN}).token == TOKEN
    assert public.replace(grpc_token="field").grpc_security({TOKEN_ENV: TOKEN}).token == "field"  # the field wins
    with pytest.raises(ValueError, match=TOKEN_ENV):  # a blank token is no token
        public.grpc_security({TOKEN_ENV: "  "})
    # Mutual TLS authenticates the caller too: accepted without a token (the files are read later).
    mutual = {TLS_ENV["client_ca"]: "ca.pem"}
    with pytest.raises(ValueError, match="certificate and key"):  # gets past the credential rule
        public.grpc_security(mutual)
    assert TOKEN not in repr(public.grpc_security({TOKEN_ENV: TOKEN}))


def _code(method, request) -> grpc.StatusCode:
    """The status code `method(request)` fails with (a stream is read to its end)."""
    with pytest.raises(grpc.RpcError) as info:
        result = method(request, timeout=5)
        if hasattr(result, "__next__"):  # a response stream: the status comes with its end
            list(result)
    return info.value.code()


def _channels(address: str):
    """(no token, wrong token, right token) channels to `address`."""
    plain = grpc.insecure_channel(address)
    return plain, with_token(grpc.insecure_channel(address), "wrong"), with_token(grpc.insecure_channel(address), TOKEN)


def _health_and_reflection(address: str, service: str) -> None:
    plain, wrong, right = _channels(address)
    try:
        # Health needs no token (orchestrator probes), reflection does.
        reply = health_pb2_grpc.HealthStub(plain).Check(health_pb2.HealthCheckRequest(service=service), timeout=5)
        assert reply.status == health_pb2.HealthCheckResponse.SERVING
        assert check(address, service) == "SERVING"
        request = reflection_pb2.ServerReflectionRequest(list_services="")
        for channel, expected in ((plain, grpc.StatusCode.UNAUTHENTICATED), (wrong, grpc.StatusCode.UNAUTHENTICATED)):
            stub = reflection_pb2_grpc.ServerReflectionStub(channel)
            assert _code(stub.ServerReflectionInfo, iter([request])) == expected
        names = next(
            iter(reflection_pb2_grpc.ServerReflectionStub(right).ServerReflectionInfo(iter([request]), timeout=5))
        )
        assert service in {s.name for s in names.list_services_response.service}
    finally:
        for channel in (plain, wrong, right):
            channel.close()


def test_the_action_server_needs_the_token_on_every_kind_of_call(clean_env, caplog):
    server = start_server(ServerConfig(port=0, backend="constant", grpc_token=TOKEN))
    plain, wrong, right = _channels(server.address)
    try:
        with caplog.at_level(logging.WARNING, logger="services.grpc_auth"):
            for channel in (plain, wrong):
                stub = action_server_pb2_grpc.ActionServerStub(channel)
                meta = action_server_pb2.GetMetadataRequest()
                assert _code(stub.GetMetadata, meta) == grpc.StatusCode.UNAUTHENTICATED
                reset = action_server_pb2.ResetRequest(episode_id="e", task_id="libero_spatial/0")
                assert _code(stub.Reset, reset) == grpc.StatusCode.UNAUTHENTICATED
                requests = iter([action_server_pb2.InferRequest()])
                code = _code(stub.InferStream, requests)
                assert code == grpc.StatusCode.UNAUTHENTICATED
        assert server.security.refused() == {"missing": 3, "wrong": 3}
        assert "GetMetadata" in caplog.text and "wrong bearer token" in caplog.text and TOKEN not in caplog.text
        assert (
            action_server_pb2_grpc.ActionServerStub(right)
            .GetMetadata(action_server_pb2.GetMetadataRequest(), timeout=5)
            .backend
            == "constant"
        )
        _health_and_reflection(server.address, "agentic_exec.v1.ActionServer")
        # The project's client sends the deployment's token from the environment.
        with ActionClient(server.address, timeout_s=5.0, retries=0) as client, pytest.raises(Exception, match="bearer"):
            client.metadata()
        clean_env.setenv(TOKEN_ENV, TOKEN)
        with ActionClient(server.address, timeout_s=5.0, retries=0) as client:
            client.reset("e", "libero_spatial/0")
            assert client.metadata().backend == "constant"
    finally:
        for channel in (plain, wrong, right):
            channel.close()
        server.stop(0)


def test_the_trainer_and_the_supervisor_need_the_token_and_the_supervisor_counts_refusals(clean_env, tmp_path):
    clean_env.setenv(TOKEN_ENV, TOKEN)  # both servers and every client of this process
    trainer = start_trainer(TrainerSettings(port=0, checkpoint_dir=tmp_path / "ckpt", hidden=(8, 8)))
    supervisor = None
    try:
        # The supervisor's trainer link gets the first policy only if it sends the token.
        supervisor = start_supervisor(
            SupervisorSettings.from_env(port=0, rest_port=0, trainer=trainer.address, trainer_wait_s=30)
        )
        assert supervisor.holder.name == "learned"
        with TrainerClient(trainer.address) as client:
            assert client.status().generation == 1
        plain, wrong, right = _channels(trainer.address)
        try:
            for channel in (plain, wrong):
                stub = trainer_pb2_grpc.TrainerStub(channel)
                status = trainer_pb2.GetStatusRequest()
                assert _code(stub.GetStatus, status) == grpc.StatusCode.UNAUTHENTICATED
                watch = trainer_pb2.WatchPolicyRequest(have_version=-1)
                assert _code(stub.WatchPolicy, watch) == grpc.StatusCode.UNAUTHENTICATED
                episode = trainer_pb2.TrainingEpisode(worker_id="w")
                assert _code(stub.SubmitEpisode, episode) == grpc.StatusCode.UNAUTHENTICATED
            assert trainer.security.refused() == {"missing": 3, "wrong": 3}
            assert trainer.core.intake.dropped["malformed"] == 0  # refused before the intake saw them
        finally:
            for channel in (plain, wrong, right):
                channel.close()
        _health_and_reflection(trainer.address, "agentic_exec.v1.Trainer")

        plain, wrong, right = _channels(supervisor.address)
        try:
            for channel in (plain, wrong):
                stub = supervisor_pb2_grpc.SupervisorStub(channel)
                config = supervisor_pb2.GetConfigRequest()
                assert _code(stub.GetConfig, config) == grpc.StatusCode.UNAUTHENTICATED
                messages = iter([supervisor_pb2.WorkerMessage()])
                code = _code(stub.Supervise, messages)
                assert code == grpc.StatusCode.UNAUTHENTICATED
            assert supervisor.registry.stats().sessions.total == 0  # no session was opened
            reply = supervisor_pb2_grpc.SupervisorStub(right).GetConfig(supervisor_pb2.GetConfigRequest(), timeout=5)
            assert reply.decision_interval == 5
        finally:
            for channel in (plain, wrong, right):
                channel.close()
        _health_and_reflection(supervisor.address, "agentic_exec.v1.Supervisor")  # one more refusal of each
        with urllib.request.urlopen(f"{supervisor.rest.url}/metrics", timeout=5) as response:
            metrics = response.read().decode()
        assert 'agentic_exec_supervisor_grpc_unauthenticated_total{reason="missing"} 3.0' in metrics
        assert 'agentic_exec_supervisor_grpc_unauthenticated_total{reason="wrong"} 3.0' in metrics
        assert TOKEN not in metrics
    finally:
        if supervisor is not None:
            supervisor.stop(0)
        trainer.stop(0)


def test_a_refused_call_is_logged_without_the_token(clean_env, caplog):
    server = start_server(ServerConfig(port=0, backend="constant", grpc_token=TOKEN))
    try:
        # A client holding a near miss of the token: neither value may reach the log.
        near_miss = TOKEN + "x"
        with with_token(grpc.insecure_channel(server.address), near_miss) as channel:
            stub = action_server_pb2_grpc.ActionServerStub(channel)
            with caplog.at_level(logging.DEBUG):
                code = _code(stub.GetMetadata, action_server_pb2.GetMetadataRequest())
        assert code == grpc.StatusCode.UNAUTHENTICATED
        assert "refused /agentic_exec.v1.ActionServer/GetMetadata" in caplog.text
        assert TOKEN not in caplog.text and near_miss not in caplog.text
    finally:
        server.stop(0)


def test_the_worker_link_to_a_supervisor_with_a_token(clean_env):
    from sim_worker.disturbance import DisturbanceConfig
    from sim_worker.episode import EpisodeSpec, run_episode
    from sim_worker.supervision import SupervisorLink
    from tests.fakes import ChunkPolicy, PointEnv

    supervisor = start_supervisor(SupervisorSettings(port=0, rest_port=None, grpc_token=TOKEN))
    try:
        clean_env.setenv(TOKEN_ENV, TOKEN)
        link = SupervisorLink(supervisor.address, worker_id="w")
        try:
            spec = EpisodeSpec("fake", 0, 0, seed=0)
            result = run_episode(PointEnv(max_steps=12), ChunkPolicy(), spec, DisturbanceConfig(), supervisor=link)
        finally:
            link.close()
        assert result is not None and supervisor.registry.stats().sessions.total == 1
        assert supervisor.security.refused() == {"missing": 0, "wrong": 0}
        assert supervisor.registry.stats().sessions.finished == 1
    finally:
        supervisor.stop(0)

"""The adapters against real servers speaking each protocol on 127.0.0.1 (no simulator).

The openpi server is built from openpi-client's own msgpack_numpy and the websockets library
and the client side is the real openpi-client package; the OpenVLA server is FastAPI + uvicorn
with json-numpy, as OpenVLA's deploy.py. LeRobot loading runs against a fake policy object.
"""

from __future__ import annotations

import socket
import time

import numpy as np
import pytest

from agentic_exec.contract import STATE_DIM
from agentic_exec.observation import Observation
from agentic_exec.policy import BackendError
from services.adapters import RemotePolicyError, backend_for_target, parse_target
from services.adapters.images import openvla_image, resize_with_pad
from services.adapters.state import libero_state
from tests.policy_servers import OpenpiServer, OpenVLAServer

TASK = "libero_spatial/0"


def _obs(instruction: str = "put the bowl on the plate", episode: str = "ep", size: int = 256) -> Observation:
    rng = np.random.default_rng(0)
    state = np.zeros(STATE_DIM, dtype=np.float32)
    state[:3], state[3:7], state[7:9] = [0.1, -0.2, 1.1], [1.0, 0.0, 0.0, 0.0], [0.039, -0.039]
    cameras = {c: rng.integers(0, 256, (size, size, 3), dtype=np.uint8) for c in ("agentview", "wrist")}
    return Observation(state=state, instruction=instruction, task_id=TASK, episode_id=episode, images=cameras)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Recorder:
    """A policy that records requests and answers a chunk [horizon, 7] of distinct rows; the
    prompt "boom" raises, "bad shape" answers a malformed chunk."""

    def __init__(self, horizon: int = 10) -> None:
        self.horizon, self.requests = horizon, []

    def openpi(self, request: dict) -> dict:
        self.requests.append(request)
        if request["prompt"] == "boom":
            raise ValueError("checkpoint has no LIBERO norm stats")
        if request["prompt"] == "bad shape":
            return {"actions": np.zeros((self.horizon, 8), np.float32)}
        return {"actions": np.arange(self.horizon * 7, dtype=np.float32).reshape(self.horizon, 7) / 100}

    def openvla(self, payload: dict) -> np.ndarray:
        self.requests.append(payload)
        if payload["instruction"] == "boom":
            raise KeyError(payload["unnorm_key"])
        return np.array([0.01, 0.02, -0.03, 0.0, 0.1, -0.1, 0.8], dtype=np.float32)


# --- openpi ---------------------------------------------------------------------------------


def test_openpi_request_reply_and_replan_length():
    policy = Recorder(horizon=10)
    with OpenpiServer(policy.openpi, metadata={"policy": "pi05_libero"}) as server:
        backend = backend_for_target(f"openpi://127.0.0.1:{server.port}")
        try:
            meta = backend.metadata()
            assert meta.chunk_size == 5 and meta.cameras == {"agentview": (256, 256), "wrist": (256, 256)}
            assert f"ws://127.0.0.1:{server.port}" in meta.description and meta.backend == "openpi"
            backend.reset("ep", TASK)
            obs = _obs()
            chunk = backend.infer(obs)
        finally:
            backend.close()
    np.testing.assert_allclose(chunk, np.arange(35, dtype=np.float32).reshape(5, 7) / 100)  # the first 5 of 10
    request = policy.requests[0]
    assert set(request) == {"observation/image", "observation/wrist_image", "observation/state", "prompt"}
    np.testing.assert_array_equal(request["observation/image"], resize_with_pad(obs.images["agentview"], 224, 224))
    np.testing.assert_array_equal(request["observation/wrist_image"], resize_with_pad(obs.images["wrist"], 224, 224))
    assert request["observation/image"].dtype == np.uint8 and request["observation/image"].shape == (224, 224, 3)
    np.testing.assert_allclose(request["observation/state"], libero_state(obs.state))
    np.testing.assert_allclose(request["observation/state"][3:6], [np.pi, 0, 0], atol=1e-6)
    assert request["prompt"] == "put the bowl on the plate"


def test_openpi_replan_steps_from_metadata_and_option():
    with OpenpiServer(Recorder(50).openpi, metadata={"replan_steps": 8}) as server:
        from_meta = backend_for_target(f"openpi://127.0.0.1:{server.port}")
        from_option = backend_for_target(f"openpi://127.0.0.1:{server.port}?replan_steps=50")
        try:
            assert from_meta.metadata().chunk_size == 8 and from_option.metadata().chunk_size == 50
            from_option.reset("ep", TASK)
            assert from_option.infer(_obs()).shape == (50, 7)
        finally:
            from_meta.close()
            from_option.close()


def test_openpi_error_frame_becomes_a_clear_error_then_reconnects():
    policy = Recorder()
    with OpenpiServer(policy.openpi) as server:
        backend = backend_for_target(f"openpi://127.0.0.1:{server.port}")
        try:
            backend.reset("ep", TASK)
            with pytest.raises(RemotePolicyError, match="failed: ValueError: checkpoint has no LIBERO norm") as err:
                backend.infer(_obs("boom"))
            assert "Traceback" in err.value.server_message
            assert backend.infer(_obs()).shape == (5, 7)  # a fresh connection
            assert server.connections == 2
            with pytest.raises(RemotePolicyError, match=r"replied actions float32 \(10, 8\)"):
                backend.infer(_obs("bad shape"))
            with pytest.raises(BackendError, match="unknown episode"):
                backend.infer(_obs(episode="never-reset"))
        finally:
            backend.close()


def test_openpi_healthz_and_unreachable_server():
    import urllib.request

    with (
        OpenpiServer(Recorder().openpi) as server,
        urllib.request.urlopen(f"http://127.0.0.1:{server.port}/healthz", timeout=5) as reply,
    ):
        assert reply.status == 200
    port = _free_port()
    t0 = time.monotonic()
    with pytest.raises(RemotePolicyError, match=rf"openpi server at 127.0.0.1:{port} is unreachable after 0.5 s"):
        backend_for_target(f"openpi://127.0.0.1:{port}?ready_timeout_s=0.5")
    assert time.monotonic() - t0 < 5


def test_openpi_reply_deadline():
    def slow(request):
        time.sleep(1.5)
        return {"actions": np.zeros((10, 7), np.float32)}

    with OpenpiServer(slow) as server:
        backend = backend_for_target(f"openpi://127.0.0.1:{server.port}", timeout_s=0.3)
        try:
            backend.reset("ep", TASK)
            t0 = time.monotonic()
            with pytest.raises(RemotePolicyError, match="no reply within 0.3 s"):
                backend.infer(_obs())
            assert time.monotonic() - t0 < 1.2  # the deadline, not the server's 1.5 s
        finally:
            backend.close()


# --- OpenVLA --------------------------------------------------------------------------------


def test_openvla_request_reply_and_gripper_mapping():
    policy = Recorder()
    with OpenVLAServer(policy.openvla) as server:
        backend = backend_for_target(f"openvla://127.0.0.1:{server.port}")
        try:
            meta = backend.metadata()
            assert meta.chunk_size == 1 and meta.cameras == {"agentview": (256, 256)}
            assert f"http://127.0.0.1:{server.port}" in meta.description
            backend.reset("ep", TASK)
            obs = _obs()
            action = backend.infer(obs)
        finally:
            backend.close()
    np.testing.assert_allclose(action, [[0.01, 0.02, -0.03, 0.0, 0.1, -0.1, -1.0]])  # 0.8 -> open (-1)
    payload = policy.requests[0]
    assert payload["instruction"] == obs.instruction and payload["unnorm_key"] == "libero_spatial"
    assert payload["image"].dtype == np.uint8 and payload["image"].shape == (224, 224, 3)
    np.testing.assert_array_equal(payload["image"], openvla_image(obs.images["agentview"]))


def test_openvla_error_string_http_errors_and_unreachable():
    policy = Recorder()
    with OpenVLAServer(policy.openvla) as server:
        backend = backend_for_target(f"openvla://127.0.0.1:{server.port}?unnorm_key=libero_spatial_no_noops")
        try:
            backend.reset("ep", TASK)
            with pytest.raises(RemotePolicyError, match="answered 'error'"):
                backend.infer(_obs("boom"))
            assert policy.requests[-1]["unnorm_key"] == "libero_spatial_no_noops"
            assert backend.infer(_obs()).shape == (1, 7)  # the server goes on serving
        finally:
            backend.close()
    port = _free_port()
    with pytest.raises(RemotePolicyError, match=rf"OpenVLA server at 127.0.0.1:{port} is unreachable"):
        backend_for_target(f"openvla://127.0.0.1:{port}?ready_timeout_s=0.3")


def test_openvla_server_gone_mid_run():
    with OpenVLAServer(Recorder().openvla) as server:
        backend = backend_for_target(f"openvla://127.0.0.1:{server.port}")
        backend.reset("ep", TASK)
        backend.infer(_obs())
    try:
        with pytest.raises(RemotePolicyError, match="OpenVLA server at http://127.0.0.1"):
            backend.infer(_obs())
    finally:
        backend.close()


# --- one flag, re-exposed as an ActionServer ------------------------------------------------


def test_serve_backend_openpi_re_exposes_it_as_an_action_server():
    from services.action_server.client import ActionServerError, RemoteBackend
    from services.action_server.server import ServerConfig, start_server

    with OpenpiServer(Recorder().openpi) as upstream:
        cfg = ServerConfig(port=0, backend="openpi", backend_options={"url": f"127.0.0.1:{upstream.port}"})
        running = start_server(cfg)
        try:
            client = RemoteBackend(f"127.0.0.1:{running.port}", timeout_s=5)
            meta = client.metadata()
            assert meta.backend == "openpi" and meta.chunk_size == 5 and set(meta.cameras) == {"agentview", "wrist"}
            client.reset("ep", TASK)
            assert client.infer(_obs()).shape == (5, 7)
            with pytest.raises(ActionServerError, match="INTERNAL.*checkpoint has no LIBERO norm stats"):
                client.infer(_obs("boom"))
            client.close()
        finally:
            running.stop(0)


def test_targets_parse_in_one_place():
    assert parse_target("10.0.0.5:50051") == (None, {})
    assert parse_target("openpi://gpu:8000?replan_steps=10") == ("openpi", {"url": "gpu:8000", "replan_steps": 10})
    assert parse_target("openvla://gpu:8000") == ("openvla", {"url": "gpu:8000"})
    assert parse_target("lerobot:///ckpt/pi05?device=cpu") == ("lerobot", {"path": "/ckpt/pi05", "device": "cpu"})
    with pytest.raises(ValueError, match="unknown scheme 'grpc'"):
        parse_target("grpc://h:1")
    with pytest.raises(ValueError, match="pickled"):
        parse_target("lerobot+grpc://h:8080")
    with pytest.raises(BackendError, match="rejected options"):
        from services.action_server.server import ServerConfig, backend_from_config

        backend_from_config(ServerConfig(backend="openpi", backend_options={"url": "h:1", "replan_step": 3}))


def test_rollout_config_checks_the_policy_server_scheme(tmp_path):
    from sim_worker.rollout import RolloutConfig

    with pytest.raises(ValueError, match="unknown scheme 'ws'"):
        RolloutConfig(tasks=[0], policy_server="ws://h:8000", run_dir=tmp_path)
    assert RolloutConfig(tasks=[0], policy_server="openpi://h:8000", run_dir=tmp_path).policy_server

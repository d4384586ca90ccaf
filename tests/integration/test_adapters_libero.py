"""Real LIBERO episodes through each adapter, exactly as `agentic-exec rollout --policy-server URL` runs them.

Behind each fake server (tests.policy_servers) the scripted expert (noise 0) answers for the
env the episode runs in (a shared in-process reference: the side channel for its privileged
state), so the episode succeeds only if every action survives the protocol and the adapter's
conversions unchanged. Slow: cameras are rendered on the CPU (EGL; a few hundred ms per step),
so the images are rendered at 128 x 128 (the adapters' render_size option; the evaluators'
256 is the default) and libero_spatial task 0 is used, which the expert solves in ~110 steps.
"""

from __future__ import annotations

import json
import sys
import types
from types import SimpleNamespace

import numpy as np
import pytest

from services.adapters.images import openvla_image, resize_with_pad
from services.adapters.state import libero_state
from sim_worker.rollout import RolloutConfig, run_rollout
from tests.policy_servers import ExpertReplay, OpenpiServer, OpenVLAServer

pytestmark = pytest.mark.slow

MAX_STEPS = 160


@pytest.fixture
def replay(monkeypatch):
    """The expert, and every LiberoEnv built during the test registered with it."""
    import sim_worker.env as env_module

    expert = ExpertReplay(chunk=10)
    base = env_module.LiberoEnv

    class SharedEnv(base):
        def __init__(self, cfg):
            super().__init__(cfg)
            expert.env = self

        def reset(self, **kwargs):
            obs, info = super().reset(**kwargs)
            expert.frames.append({name: image.copy() for name, image in obs.images.items()})
            return obs, info

    expert.frames = []
    monkeypatch.setattr(env_module, "LiberoEnv", SharedEnv)
    return expert


def _rollout(target: str, tmp_path):
    cfg = RolloutConfig(
        suite="libero_spatial",
        tasks=[0],
        episodes=1,
        workers=0,
        policy_server=target,
        max_steps=MAX_STEPS,
        run_dir=tmp_path,
        call_timeout_s=30,
    )
    summary = run_rollout(cfg, progress=False)
    (episode,) = sorted((tmp_path / "episodes").glob("*.npz"))
    return summary, np.load(episode), json.loads((tmp_path / "config.json").read_text())


def test_openpi_server_runs_a_successful_libero_episode(replay, tmp_path):
    # The server's metadata asks for replanning after every action (the expert is closed loop);
    # its chunks are 10 long and rows 1-9 are 9.0, which must never be executed.
    with OpenpiServer(replay.openpi, metadata={"replan_steps": 1}) as server:
        target = f"openpi://127.0.0.1:{server.port}?render_size=128"
        summary, record, config = _rollout(target, tmp_path)
    assert summary["success_rate"] == 1.0, summary
    assert config["policy_server"] == target
    assert summary["policy"]["backend"] == "openpi" and f"127.0.0.1:{server.port}" in summary["policy"]["description"]
    np.testing.assert_array_equal(record["policy_actions"], np.array(replay.actions))
    first = replay.requests[0]
    assert first["observation/image"].shape == (224, 224, 3) and first["observation/image"].dtype == np.uint8
    frames = replay.frames[0]
    np.testing.assert_array_equal(first["observation/image"], resize_with_pad(frames["agentview"], 224, 224))
    np.testing.assert_array_equal(first["observation/wrist_image"], resize_with_pad(frames["wrist"], 224, 224))
    for proprio, request in zip(record["proprio"], replay.requests, strict=False):
        np.testing.assert_allclose(request["observation/state"], libero_state(proprio), atol=1e-6)
    assert first["prompt"] == "pick up the black bowl between the plate and the ramekin and place it on the plate"


def test_openvla_server_runs_a_successful_libero_episode(replay, tmp_path):
    with OpenVLAServer(replay.openvla) as server:
        target = f"openvla://127.0.0.1:{server.port}?render_size=128"
        summary, record, _ = _rollout(target, tmp_path)
    assert summary["success_rate"] == 1.0, summary
    assert summary["policy"]["backend"] == "openvla" and f"127.0.0.1:{server.port}" in summary["policy"]["description"]
    # Gripper sent in OpenVLA's [0, 1] (1 = open), executed after normalise + invert as the expert's -1/+1.
    np.testing.assert_array_equal(record["policy_actions"], np.array(replay.actions))
    first = replay.requests[0]
    assert first["unnorm_key"] == "libero_spatial" and first["image"].shape == (224, 224, 3)
    np.testing.assert_array_equal(first["image"], openvla_image(replay.frames[0]["agentview"]))


def test_lerobot_checkpoint_runs_a_successful_libero_episode(replay, tmp_path, monkeypatch):
    import torch

    features = {
        "observation.images.image": SimpleNamespace(shape=(3, 128, 128)),
        "observation.images.image2": SimpleNamespace(shape=(3, 128, 128)),
        "observation.state": SimpleNamespace(shape=(8,)),
    }
    config = SimpleNamespace(type="smolvla", input_features=features, n_action_steps=1, device=None)

    class ReplayPolicy:
        """A LeRobot policy object whose select_action is the expert's action."""

        def __init__(self):
            self.config = config

        @classmethod
        def from_pretrained(cls, path, config=None):
            return cls()

        def eval(self):
            return self

        def reset(self):
            pass

        def select_action(self, batch):
            assert batch["observation.images.image"].shape == (1, 3, 128, 128)
            return torch.from_numpy(replay.action({"state": batch["observation.state"]}))[None]

    configs = types.ModuleType("lerobot.configs.policies")
    configs.PreTrainedConfig = SimpleNamespace(from_pretrained=lambda path: config)
    factory = types.ModuleType("lerobot.policies.factory")
    factory.get_policy_class = lambda kind: ReplayPolicy
    factory.make_pre_post_processors = lambda cfg, pretrained_path=None, **kw: (lambda b: b, lambda a: a)
    for name in ("lerobot", "lerobot.configs", "lerobot.policies"):
        monkeypatch.setitem(sys.modules, name, types.ModuleType(name))
    monkeypatch.setitem(sys.modules, "lerobot.configs.policies", configs)
    monkeypatch.setitem(sys.modules, "lerobot.policies.factory", factory)

    summary, record, _ = _rollout("lerobot:///checkpoints/smolvla_libero?device=cpu", tmp_path)
    assert summary["success_rate"] == 1.0, summary
    assert summary["policy"]["backend"] == "lerobot"
    np.testing.assert_array_equal(record["policy_actions"], np.array(replay.actions))
    for proprio, request in zip(record["proprio"], replay.requests, strict=False):
        np.testing.assert_allclose(request["state"][0].numpy(), libero_state(proprio), atol=1e-6)

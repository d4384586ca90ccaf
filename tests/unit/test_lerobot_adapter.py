"""The `lerobot` backend's loading and inference code against a fake LeRobot policy object.

LeRobot itself (multi-GB CUDA torch) is not installed here; the fake stands in for
`PreTrainedPolicy` (config with input features, `select_action`, `predict_action_chunk`,
`reset`) and for LeRobot's modules where `load_pretrained` imports them.
"""

from __future__ import annotations

import sys
import types
from types import SimpleNamespace

import numpy as np
import pytest
import torch

from agentic_exec.contract import STATE_DIM
from agentic_exec.observation import Observation
from agentic_exec.policy import BackendError
from services.adapters import backend_for_target
from services.adapters.lerobot import LeRobotBackend, lerobot_batch, load_pretrained
from services.adapters.state import libero_state

TASK = "libero_spatial/0"


def _config(state_dim=8, size=256, images=("observation.images.image", "observation.images.image2")):
    features = {key: SimpleNamespace(shape=(3, size, size)) for key in images}
    features["observation.state"] = SimpleNamespace(shape=(state_dim,))
    return SimpleNamespace(type="pi05", input_features=features, n_action_steps=10, device=None)


class FakePolicy:
    """Records calls; select_action pops from a queue of distinct actions, refilled per chunk."""

    def __init__(self, config=None):
        self.config = config or _config()
        self.batches, self.resets = [], 0
        self._queue: list[torch.Tensor] = []

    @classmethod
    def from_pretrained(cls, path, config=None):
        policy = cls(config)
        policy.loaded_from = path
        return policy

    def eval(self):
        return self

    def reset(self):
        self.resets += 1
        self._queue.clear()

    def predict_action_chunk(self, batch):
        self.batches.append(batch)
        return torch.arange(50 * 7, dtype=torch.float32).reshape(1, 50, 7) / 1000

    def select_action(self, batch):
        if not self._queue:
            self._queue = list(self.predict_action_chunk(batch)[0, : self.config.n_action_steps])
        return self._queue.pop(0)[None]


def _processors(calls):
    def pre(batch):
        calls.append("pre")
        return {**batch, "preprocessed": True}

    def post(action):
        calls.append("post")
        return action * 2

    return pre, post


def _obs(episode="ep", size=256):
    state = np.zeros(STATE_DIM, dtype=np.float32)
    state[3:7] = [0, 0, 0, 1]
    rng = np.random.default_rng(0)
    images = {c: rng.integers(0, 256, (size, size, 3), dtype=np.uint8) for c in ("agentview", "wrist")}
    return Observation(state=state, instruction="open the drawer", task_id=TASK, episode_id=episode, images=images)


def _backend(policy=None, **options):
    calls = []
    policy = policy or FakePolicy()
    backend = LeRobotBackend(loader=lambda path, device: (policy, *_processors(calls)), path="/ckpt", **options)
    return backend, policy, calls


def test_batch_is_lerobots_libero_observation():
    obs = _obs()
    batch = lerobot_batch(obs, {"observation.images.image": "agentview", "observation.images.image2": "wrist"})
    image = batch["observation.images.image"]
    assert image.shape == (1, 3, 256, 256) and image.dtype == torch.float32
    assert torch.allclose(image[0, :, 5, 7], torch.from_numpy(obs.images["agentview"][5, 7] / 255.0).float())
    assert torch.equal(batch["observation.state"][0], torch.from_numpy(libero_state(obs.state)))
    assert batch["task"] == ["open the drawer"]


def test_select_action_mode_resets_per_episode():
    backend, policy, calls = _backend(device="cpu")
    meta = backend.metadata()
    assert meta.chunk_size == 1 and meta.cameras == {"agentview": (256, 256), "wrist": (256, 256)}
    assert "pi05" in meta.description and "/ckpt" in meta.description
    backend.reset("ep", TASK)
    first = backend.infer(_obs())
    second = backend.infer(_obs())
    np.testing.assert_allclose(first, np.arange(7)[None] / 1000 * 2)  # post-processed
    np.testing.assert_allclose(second, np.arange(7, 14)[None] / 1000 * 2)  # the policy's own queue
    assert calls == ["pre", "post", "pre", "post"] and policy.batches[0]["preprocessed"]
    resets = policy.resets
    backend.reset("ep2", TASK)
    assert policy.resets == resets + 1
    np.testing.assert_allclose(backend.infer(_obs("ep2")), first)  # a fresh queue
    backend.infer(_obs("ep"))  # another episode interleaved: its queue is not reused
    assert policy.resets == resets + 2
    with pytest.raises(BackendError, match="unknown episode"):
        backend.infer(_obs("never"))


def test_chunk_mode_returns_n_action_steps():
    backend, _, _ = _backend(device="cpu", chunk=True)
    assert backend.metadata().chunk_size == 10
    backend.reset("ep", TASK)
    chunk = backend.infer(_obs())
    np.testing.assert_allclose(chunk, np.arange(70).reshape(10, 7) / 1000 * 2)


def test_incompatible_policies_are_refused():
    with pytest.raises(BackendError, match=r"state of shape \(16,\)"):
        _backend(FakePolicy(_config(state_dim=16)), device="cpu")
    with pytest.raises(BackendError, match="no image input features"):
        _backend(FakePolicy(_config(images=())), device="cpu")
    backend, _, _ = _backend(FakePolicy(_config(images=("observation.images.top",), size=128)), device="cpu")
    assert backend.metadata().cameras == {"agentview": (128, 128)}
    backend, _, _ = _backend(device="cpu", image_keys="observation.images.image2:agentview")
    assert backend.image_keys == {"observation.images.image2": "agentview"}


def _fake_lerobot(monkeypatch, calls):
    """LeRobot's modules as load_pretrained imports them."""
    config = _config()
    configs = types.ModuleType("lerobot.configs.policies")
    configs.PreTrainedConfig = SimpleNamespace(from_pretrained=lambda path: calls.append(("config", path)) or config)
    factory = types.ModuleType("lerobot.policies.factory")
    factory.get_policy_class = lambda kind: calls.append(("class", kind)) or FakePolicy

    def make_pre_post_processors(policy_cfg, pretrained_path=None, **kwargs):
        calls.append(("processors", pretrained_path, kwargs))
        return _processors([])

    factory.make_pre_post_processors = make_pre_post_processors
    for name in ("lerobot", "lerobot.configs", "lerobot.policies"):
        monkeypatch.setitem(sys.modules, name, types.ModuleType(name))
    monkeypatch.setitem(sys.modules, "lerobot.configs.policies", configs)
    monkeypatch.setitem(sys.modules, "lerobot.policies.factory", factory)
    return config


def test_load_pretrained_follows_lerobots_loading(monkeypatch):
    calls = []
    config = _fake_lerobot(monkeypatch, calls)
    policy, pre, post = load_pretrained("/ckpt/pi05_libero", "cpu")
    assert policy.loaded_from == "/ckpt/pi05_libero" and policy.config is config and config.device == "cpu"
    assert calls[:2] == [("config", "/ckpt/pi05_libero"), ("class", "pi05")]
    assert calls[2] == (
        "processors",
        "/ckpt/pi05_libero",
        {"preprocessor_overrides": {"device_processor": {"device": "cpu"}}},
    )
    backend = backend_for_target("lerobot:///ckpt/pi05_libero?device=cpu")
    assert backend.metadata().settings["path"] == "/ckpt/pi05_libero"


def test_missing_lerobot_is_a_clear_error(monkeypatch):
    monkeypatch.setitem(sys.modules, "lerobot", None)
    with pytest.raises(BackendError, match=r"needs LeRobot.*agentic-exec\[lerobot\]"):
        load_pretrained("/ckpt", "cpu")

"""The warm start's pieces (agentic_exec/method/imitation.py): class weights, returns, and an
actor that learns a teacher's rare recoveries from observations that show when they come."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from agentic_exec.method.imitation import ImitationConfig, class_weights, discounted_returns, imitate
from agentic_exec.method.network import ActorCritic, NetworkConfig
from agentic_exec.method.rewards import RewardConfig

torch.set_num_threads(1)


def test_class_weights_average_one_and_favour_rare_modes():
    modes = np.array([0] * 90 + [1] * 9 + [2] * 1)
    w = class_weights(modes, 0.5)
    freq = np.array([0.9, 0.09, 0.01, 0.0])
    assert (w * freq).sum() == pytest.approx(1.0) and w[3] == 0.0
    assert w[2] / w[0] == pytest.approx(np.sqrt(90.0)) and w[0] < w[1] < w[2]
    np.testing.assert_allclose(class_weights(modes, 0.0)[:3], 1.0)


def test_discounted_returns_follow_the_trainers_rewards():
    rewards = RewardConfig()
    ret = discounted_returns([0, 1, 0], "success", rewards, gamma=0.5)
    r = [-0.02, -0.12, -0.02 + 1.0]
    assert ret.tolist() == pytest.approx([r[0] + 0.5 * r[1] + 0.25 * r[2], r[1] + 0.5 * r[2], r[2]])
    assert discounted_returns([0, 0], "timeout", rewards, 1.0)[-1] == pytest.approx(-1.02)
    assert discounted_returns([0, 0], "cut", rewards, 1.0)[-1] == pytest.approx(-0.02)


def test_imitation_learns_rare_recoveries_and_the_returns():
    rng = np.random.default_rng(0)
    n, d = 2000, 12
    obs = rng.normal(size=(n, d)).astype(np.float32)
    modes = np.zeros(n, dtype=np.int64)
    modes[obs[:, 0] > 1.6] = 1  # ~5%: the teacher RETRYs when feature 0 is high
    modes[obs[:, 1] > 2.0] = 2  # ~2%: REPAIRs when feature 1 is
    privileged = rng.normal(size=(n, 2)).astype(np.float32)
    returns = (privileged[:, 0] * 0.5).astype(np.float32)  # only the critic's input tells the return
    network = ActorCritic(NetworkConfig(obs_dim=d, privileged_dim=2, actor_hidden=(32,), critic_hidden=(32,)), seed=0)
    cfg = ImitationConfig(epochs=40, learning_rate=3e-3)
    metrics = imitate(network, obs, privileged, modes, returns, cfg, torch.Generator().manual_seed(0))
    assert metrics["imitation/recall_retry"] > 0.8 and metrics["imitation/recall_repair"] > 0.6
    assert metrics["imitation/recall_execute"] > 0.9 and metrics["imitation/decisions"] == n
    with torch.no_grad():
        value = network.value(torch.from_numpy(obs), torch.from_numpy(privileged)).numpy()
    assert np.corrcoef(value, returns)[0, 1] > 0.9
    with pytest.raises(ValueError):
        imitate(network, obs[:0], privileged[:0], modes[:0], returns[:0], cfg, torch.Generator())

"""PPO learns the synthetic execution task (agentic_exec/method/synthetic.py) from its rewards.

The trained policy, run as deployed (greedy), must close >= 90 % of the gap between
always-execute and the oracle in a fixed number of updates. The episode returns of this task are
negative for every policy (~50 decisions x -0.02 outweigh the +1 of success), so "90 % of the
optimal return" is measured on that gap: score = (R - R_always) / (R_oracle - R_always).

The same loop with a deliberate bug must miss the criterion (the test would catch it): the
advantage sign flipped, or the behaviour log-probabilities off by one decision. Those runs take
as long as the real one and are skipped unless AGENTIC_EXEC_PPO_BROKEN=1.
"""

from __future__ import annotations

import dataclasses
import os
import time

import numpy as np
import pytest
import torch

from agentic_exec.contract import ROW_DIM, ROW_Q_LOCAL, ExecutionMode
from agentic_exec.method.network import ActorCritic, NetworkConfig
from agentic_exec.method.ppo import PPOConfig, apply_mode_prior, make_batch, ppo_update
from agentic_exec.method.rewards import Outcome, RewardConfig
from agentic_exec.method.synthetic import (
    NOMINAL,
    PRIVILEGED_DIM,
    SLIP,
    SyntheticConfig,
    SyntheticEnv,
    baselines,
    collect_episodes,
    evaluate,
    greedy,
    oracle,
)

UPDATES = 40
ENVS = 32
#: The method's PPO with half the default batch: twice the updates for the same data, which
#: this task learns from faster per second.
PPO = PPOConfig(batch_decisions=2048)
NETWORK = (64, 64)
EVAL_EPISODES, EVAL_SEED = 300, 10_000
CRITERION = 0.9


def train(variant: str = "correct", updates: int = UPDATES, seed: int = 0) -> dict:
    """Train from scratch with fixed seeds; returns the figures of the trained greedy policy."""
    torch.set_num_threads(1)
    env_cfg = SyntheticConfig()
    net_cfg = NetworkConfig(
        obs_dim=env_cfg.obs_dim, privileged_dim=PRIVILEGED_DIM, actor_hidden=NETWORK, critic_hidden=NETWORK
    )
    network = ActorCritic(net_cfg, seed=seed)
    apply_mode_prior(network, PPO.initial_mode_probs)
    optimizer = PPO.optimizer(network)
    rng, generator = np.random.default_rng(seed), torch.Generator().manual_seed(seed)
    env = SyntheticEnv(env_cfg, ENVS, seed=seed + 1)
    start = time.perf_counter()
    for _ in range(updates):
        episodes = collect_episodes(env, network, rng, PPO.batch_decisions)
        if variant == "shifted_log_probs":  # bookkeeping bug: each decision gets the previous one's log-prob
            episodes = [dataclasses.replace(e, log_probs=np.roll(e.log_probs, 1)) for e in episodes]
        network.update_normalizer(
            np.concatenate([e.obs for e in episodes]), np.concatenate([e.privileged for e in episodes])
        )
        batch = make_batch(episodes, network, RewardConfig(), PPO)
        if variant == "flipped_advantage":
            batch = dataclasses.replace(batch, advantages=-batch.advantages)
        metrics = ppo_update(network, optimizer, batch, PPO, generator)
    trained = evaluate(greedy(network), env_cfg, EVAL_EPISODES, EVAL_SEED)
    reference = baselines(env_cfg, EVAL_EPISODES, EVAL_SEED)
    best, baseline = reference["oracle"], reference["always-execute"]
    score = (trained.mean_return - baseline.mean_return) / (best.mean_return - baseline.mean_return)
    figures = {
        "variant": variant,
        "return": trained.mean_return,
        "oracle": best.mean_return,
        "always_execute": baseline.mean_return,
        "score": score,
        "success": trained.success_rate,
        "mode_share": trained.mode_share,
        "seconds": time.perf_counter() - start,
        "approx_kl": metrics["losses/approx_kl"],
        "explained_variance": metrics["losses/explained_variance"],
    }
    print(figures)
    return figures


def meets_criterion(f: dict) -> bool:
    return f["score"] >= CRITERION and f["return"] > f["always_execute"]


def test_the_synthetic_task_has_the_real_interface_and_is_reproducible():
    cfg = SyntheticConfig()
    env = SyntheticEnv(cfg, 4, seed=3)
    obs = env.obs()
    assert obs.shape == (4, 20 * ROW_DIM) and obs.dtype == np.float32
    rows = obs.reshape(4, 20, ROW_DIM)
    assert not rows[:, :15].any() and rows[:, 15:].any()  # one interval of K = 5 steps so far, zeros before
    assert np.all(rows[:, 15:, ROW_Q_LOCAL] > 0.7) and env.privileged().shape == (4, PRIVILEGED_DIM)
    a, b = evaluate(oracle, cfg, 50, seed=1), evaluate(oracle, cfg, 50, seed=1)
    assert a == b and a.success_rate == 1.0


def test_faults_show_in_the_newest_rows_and_only_their_recovery_clears_them():
    env = SyntheticEnv(SyntheticConfig(onset_prob=1.0, slip_share=1.0, distractor_prob=0.0), 2, seed=0)
    obs, _, _ = env.step([ExecutionMode.EXECUTE] * 2)  # every env now slips
    assert (env.fault == SLIP).all() and np.all(obs.reshape(2, 20, ROW_DIM)[:, -1, ROW_Q_LOCAL] < 0.5)
    env.config = SyntheticConfig(onset_prob=0.0)
    env.step([ExecutionMode.REPAIR, ExecutionMode.RETRY])
    assert env.fault.tolist() == [SLIP, NOMINAL]
    for _ in range(2):
        env.step([ExecutionMode.EXECUTE] * 2)
    assert env.outcome == [None, None]
    env.step([ExecutionMode.EXECUTE] * 2)
    assert env.outcome == [Outcome.FAILURE, None]  # the fourth decision that left the slip in place


@pytest.mark.timeout(300)
def test_ppo_learns_the_synthetic_task():
    figures = train()
    assert figures["oracle"] > figures["always_execute"] + 0.4  # the task has something to learn
    assert meets_criterion(figures), figures
    assert figures["success"] >= 0.95


@pytest.mark.skipif(os.environ.get("AGENTIC_EXEC_PPO_BROKEN") != "1", reason="set AGENTIC_EXEC_PPO_BROKEN=1")
@pytest.mark.parametrize("variant", ["flipped_advantage", "shifted_log_probs"])
def test_the_criterion_catches_broken_ppo(variant):
    assert not meets_criterion(train(variant))

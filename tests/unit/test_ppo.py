"""PPO's pieces (agentic_exec/method/ppo.py) against hand-computed values, the trainer/policy
log-probability agreement, and the running normaliser (normalization.py) through checkpoints."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import safetensors
import safetensors.torch
import torch

from agentic_exec.method.network import ActorCritic, CheckpointError, CheckpointMeta, NetworkConfig, load_checkpoint
from agentic_exec.method.normalization import RunningNormalizer
from agentic_exec.method.policies import LearnedPolicy
from agentic_exec.method.ppo import (
    Episode,
    PPOBatch,
    PPOConfig,
    apply_mode_prior,
    batch_diagnostics,
    compute_gae,
    explained_variance,
    make_batch,
    normalize,
    ppo_losses,
    ppo_update,
)
from agentic_exec.method.rewards import RewardConfig, episode_rewards
from agentic_exec.method.synthetic import sample_modes

torch.set_num_threads(1)
OBS, PRIV = 50, 3
SMALL = NetworkConfig(obs_dim=OBS, privileged_dim=PRIV, actor_hidden=(16, 16), critic_hidden=(16,))
RAW = PPOConfig(normalize_advantages=False)


# --- GAE ----------------------------------------------------------------------------------------


def test_gae_by_hand_with_a_terminated_and_a_truncated_episode():
    # episode A: decisions 0-2, terminated; episode B: decisions 3-4, truncated, V(after 4) = 4
    rewards = [1.0, 0.0, 2.0, 1.0, 1.0]
    values = [0.5, 1.0, 1.5, 2.0, 3.0]
    terminated = [False, False, True, False, False]
    truncated = [False, False, False, False, True]
    bootstrap = [np.nan, np.nan, np.nan, np.nan, 4.0]
    adv, ret = compute_gae(rewards, values, terminated, truncated, bootstrap, gamma=0.5, lam=0.5)
    # gamma * lam = 0.25. A: d2 = 2 - 1.5 = 0.5 (nothing after a termination, not V[3]);
    # d1 = 0 + 0.5 * 1.5 - 1 = -0.25, A1 = -0.25 + 0.25 * 0.5; d0 = 1 + 0.5 * 1 - 0.5 = 1, A0 = 1 + 0.25 * A1.
    # B: d4 = 1 + 0.5 * 4 - 3 = 0 (bootstrapped); d3 = 1 + 0.5 * 3 - 2 = 0.5, A3 = 0.5 + 0.25 * 0.
    np.testing.assert_allclose(adv, [0.96875, -0.125, 0.5, 0.5, 0.0])
    np.testing.assert_allclose(ret, np.add(adv, values))


def test_gae_with_lambda_one_is_the_discounted_return():
    rewards, values = np.array([0.1, 0.2, 0.3]), np.array([5.0, -3.0, 2.0])
    _, ret = compute_gae(rewards, values, [False, False, True], [False] * 3, [np.nan] * 3, gamma=0.9, lam=1.0)
    np.testing.assert_allclose(ret, [0.1 + 0.9 * 0.2 + 0.81 * 0.3, 0.2 + 0.9 * 0.3, 0.3])


def test_gae_refuses_a_batch_that_ends_mid_episode():
    with pytest.raises(ValueError, match="must end an episode"):
        compute_gae([0.0, 0.0], [0.0, 0.0], [False, False], [False, False], [0.0, 0.0], 0.99, 0.95)


# --- losses -------------------------------------------------------------------------------------


def _losses(cfg=RAW, ratio=(1.0, 1.5, 0.5), advantages=(1.0, 1.0, -2.0)):
    new_log_prob = torch.log(torch.tensor(ratio)).requires_grad_()
    terms = ppo_losses(
        new_log_prob,
        torch.zeros(3),
        torch.tensor(advantages),
        torch.tensor([1.0, 2.0, 3.0]),
        torch.tensor([1.0, 1.0, 1.0]),
        torch.tensor([1.0, 0.5, 0.0]),
        cfg,
    )
    return new_log_prob, terms


def test_losses_by_hand():
    _, t = _losses()
    # policy: max(-A r, -A clip(r)) = [-1, max(-1.5, -1.2), max(1.0, 1.6)] = [-1, -1.2, 1.6]
    assert float(t.policy_loss) == pytest.approx(-0.2)
    assert float(t.value_loss) == pytest.approx(5.0 / 3.0)  # mean squared error [0, 1, 4]
    assert float(t.entropy) == pytest.approx(0.5)
    assert float(t.loss.detach()) == pytest.approx(-0.2 + 0.1 * 5.0 / 3.0 - 0.01 * 0.5)
    kl = [0.0, 0.5 - math.log(1.5), -0.5 - math.log(0.5)]  # (r - 1) - log r
    assert float(t.approx_kl) == pytest.approx(sum(kl) / 3, rel=1e-6)
    assert float(t.clipfrac) == pytest.approx(2.0 / 3.0)


def test_clipped_decisions_give_no_policy_gradient():
    new_log_prob, t = _losses(PPOConfig(normalize_advantages=False, value_coef=0.0, entropy_coef=0.0))
    t.loss.backward()
    # only the unclipped decision (r = 1, A = 1) pulls: d(-A r / 3) / d log r = -A r / 3
    np.testing.assert_allclose(new_log_prob.grad.numpy(), [-1.0 / 3.0, 0.0, 0.0], atol=1e-7)
    # inside the range nothing is clipped: every decision pulls with -A r / 3
    new_log_prob, t = _losses(PPOConfig(normalize_advantages=False, value_coef=0.0, entropy_coef=0.0), (1.0, 1.1, 0.95))
    t.loss.backward()
    assert float(t.clipfrac) == 0.0
    np.testing.assert_allclose(new_log_prob.grad.numpy(), [-1.0 / 3, -1.1 / 3, 2.0 * 0.95 / 3], rtol=1e-6)


def test_advantage_normalisation():
    adv = torch.tensor([1.0, 1.0, -2.0, 4.0])
    z = normalize(adv)
    assert float(z.mean()) == pytest.approx(0.0, abs=1e-6) and float(z.std()) == pytest.approx(1.0, abs=1e-6)
    assert normalize(torch.tensor([3.0])).tolist() == [0.0]
    _, on = _losses(PPOConfig(), advantages=(1.0, 1.0, -2.0))
    _, by_hand = _losses(RAW, advantages=tuple(normalize(torch.tensor([1.0, 1.0, -2.0])).tolist()))
    assert float(on.policy_loss) == pytest.approx(float(by_hand.policy_loss))


def test_explained_variance():
    assert explained_variance([1.0, 2.0, 3.0], [1.0, 2.0, 3.0]) == 1.0
    assert explained_variance([2.0, 2.0, 2.0], [1.0, 2.0, 3.0]) == pytest.approx(0.0)
    assert math.isnan(explained_variance([1.0, 2.0], [1.0, 1.0]))


def test_config_fixed_constants_and_validation():
    cfg = PPOConfig()
    assert (cfg.learning_rate, cfg.gamma, cfg.clip_coef, cfg.value_coef, cfg.entropy_coef) == (
        1e-4,
        0.99,
        0.2,
        0.1,
        0.01,
    )
    assert cfg.gae_lambda == 0.95
    with pytest.raises(ValueError, match="gae_lambda=1.5 must be in"):
        PPOConfig(gae_lambda=1.5)
    with pytest.raises(ValueError, match="initial_mode_probs"):
        PPOConfig(initial_mode_probs=(0.5, 0.5))
    with pytest.raises(ValueError, match="target_kl"):
        PPOConfig(target_kl=0.0)


# --- the update ---------------------------------------------------------------------------------


def _random_batch(network: ActorCritic, n: int = 256, seed: int = 0) -> PPOBatch:
    rng = np.random.default_rng(seed)
    obs = torch.from_numpy(rng.normal(size=(n, OBS)).astype(np.float32))
    priv = torch.from_numpy(rng.normal(size=(n, PRIV)).astype(np.float32))
    modes = torch.from_numpy(rng.integers(0, 4, n))
    with torch.no_grad():
        log_probs, _, values = network.evaluate(obs, modes, priv)
    advantages = torch.from_numpy(rng.normal(size=n).astype(np.float32))
    return PPOBatch(obs, priv, modes, log_probs, values, advantages, advantages + values)


def _full_loss(network, batch, cfg):
    with torch.no_grad():
        lp, ent, v = network.evaluate(batch.obs, batch.modes, batch.privileged)
        return float(ppo_losses(lp, batch.log_probs, batch.advantages, v, batch.returns, ent, cfg).loss)


def test_an_update_lowers_the_loss_and_reports_the_metrics():
    network = ActorCritic(SMALL, seed=1)
    cfg = PPOConfig(update_epochs=4, num_minibatches=4, learning_rate=1e-3)
    batch = _random_batch(network)
    before = _full_loss(network, batch, cfg)
    metrics = ppo_update(network, cfg.optimizer(network), batch, cfg, torch.Generator().manual_seed(0))
    assert _full_loss(network, batch, cfg) < before
    names = ["policy_loss", "value_loss", "entropy", "approx_kl", "clipfrac", "explained_variance", "grad_norm"]
    assert {f"losses/{n}" for n in names} <= set(metrics)
    assert metrics["ppo/minibatches"] == 16 and metrics["ppo/early_stop"] == 0.0
    assert all(math.isfinite(v) for v in metrics.values())


def test_target_kl_stops_the_update_early():
    network = ActorCritic(SMALL, seed=1)
    cfg = PPOConfig(update_epochs=8, num_minibatches=4, learning_rate=1e-2, target_kl=1e-6)
    metrics = ppo_update(network, cfg.optimizer(network), _random_batch(network), cfg, torch.Generator())
    assert metrics["ppo/early_stop"] == 1.0 and metrics["ppo/minibatches"] < 32


def test_the_update_is_reproducible_from_its_seeds():
    def run():
        network = ActorCritic(SMALL, seed=2)
        cfg = PPOConfig(update_epochs=2)
        ppo_update(network, cfg.optimizer(network), _random_batch(network), cfg, torch.Generator().manual_seed(5))
        return torch.cat([p.detach().flatten() for p in network.parameters()])

    torch.testing.assert_close(run(), run(), rtol=0, atol=0)


def test_make_batch_rewards_values_and_bootstrap():
    network = ActorCritic(SMALL, seed=3)
    rng = np.random.default_rng(0)

    def episode(modes, outcome, cut=False):
        t = len(modes)
        return Episode(
            obs=rng.normal(size=(t, OBS)).astype(np.float32),
            modes=np.array(modes),
            log_probs=np.full(t, -1.0),
            outcome=outcome,
            privileged=rng.normal(size=(t, PRIV)).astype(np.float32),
            final_obs=rng.normal(size=OBS).astype(np.float32) if cut else None,
            final_privileged=rng.normal(size=PRIV).astype(np.float32) if cut else None,
        )

    episodes = [episode([0, 1, 0], "success"), episode([0, 2], "cut", cut=True)]
    batch = make_batch(episodes, network, RewardConfig(), PPOConfig())
    assert len(batch) == 5 and batch.privileged.shape == (5, PRIV)
    with torch.no_grad():
        obs = torch.from_numpy(np.concatenate([e.obs for e in episodes]))
        priv = torch.from_numpy(np.concatenate([e.privileged for e in episodes]))
        values = network.value(obs, priv).double().numpy()
        tail = network.value(
            torch.from_numpy(episodes[1].final_obs)[None], torch.from_numpy(episodes[1].final_privileged)[None]
        )
    flags = [episode_rewards(e.modes, e.outcome) for e in episodes]
    _, want = compute_gae(
        np.concatenate([f.rewards for f in flags]),
        values,
        np.concatenate([f.terminated for f in flags]),
        np.concatenate([f.truncated for f in flags]),
        [0, 0, 0, 0, float(tail[0])],
        0.99,
        0.95,
    )
    np.testing.assert_allclose(batch.returns.numpy(), want, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(batch.values.numpy(), values, rtol=1e-6)
    with pytest.raises(ValueError, match="needs final_obs"):
        make_batch([episode([0], "cut")], network, RewardConfig(), PPOConfig())
    short = episode([0, 0], "success")
    short.log_probs = short.log_probs[:1]
    with pytest.raises(ValueError, match="episode 0: 2 modes need 2 observations of 50 and 2 log-probs"):
        make_batch([short], network, RewardConfig(), PPOConfig())


# --- the trainer recomputes the policy's log-probabilities ----------------------------------------


def _fitted(network: ActorCritic, seed: int = 0) -> ActorCritic:
    rng = np.random.default_rng(seed)
    network.update_normalizer(rng.normal(2.0, 3.0, size=(500, OBS)), rng.normal(-1.0, 0.5, size=(500, PRIV)))
    return network


def test_evaluate_recomputes_learned_policy_log_probs_so_the_first_ratio_is_one():
    network = _fitted(ActorCritic(SMALL, seed=4))
    apply_mode_prior(network, (0.4, 0.3, 0.2, 0.1))
    policy = LearnedPolicy(network, CheckpointMeta(network=SMALL, history_length=2))
    rng = np.random.default_rng(7)
    obs = rng.normal(2.0, 3.0, size=(64, OBS)).astype(np.float32)
    session = np.random.default_rng(11)
    acted = [policy.act(o, True, session) for o in obs]
    modes = torch.tensor([int(m) for m, _, _ in acted])
    old = torch.tensor([lp for _, lp, _ in acted], dtype=torch.float32)
    with torch.no_grad():
        new, _, _ = network.evaluate(torch.from_numpy(obs), modes, torch.zeros(64, PRIV))
    np.testing.assert_allclose(new.numpy(), old.numpy(), atol=1e-6)
    np.testing.assert_allclose(torch.exp(new - old).numpy(), 1.0, atol=1e-6)
    # the batched sampler of the synthetic rollouts draws the same modes from the same stream
    batched, log_probs = sample_modes(network, obs, np.random.default_rng(11))
    assert batched.tolist() == modes.tolist()
    np.testing.assert_allclose(log_probs, old.numpy(), atol=1e-6)


def test_the_actor_never_sees_the_privileged_input():
    network = _fitted(ActorCritic(SMALL, seed=5))
    obs = torch.randn(8, OBS)
    a, b = torch.randn(8, PRIV), torch.randn(8, PRIV)
    with torch.no_grad():
        la, _, va = network.evaluate(obs, torch.zeros(8, dtype=torch.long), a)
        lb, _, vb = network.evaluate(obs, torch.zeros(8, dtype=torch.long), b)
    torch.testing.assert_close(la, lb)
    assert not torch.allclose(va, vb)


# --- the normaliser -------------------------------------------------------------------------------


def test_normalizer_merges_batches_like_one_batch():
    rng = np.random.default_rng(0)
    x = rng.normal(3.0, 2.0, size=(1000, 4))
    x[:, 3] = 7.0  # a constant feature
    norm = RunningNormalizer(4, clip=5.0)
    probe = torch.from_numpy(x[:3].astype(np.float32))
    assert torch.equal(norm(probe), probe)  # identity before the first update
    for chunk in np.array_split(x, [1, 10, 400]):
        norm.update(chunk)
    assert float(norm.count) == 1000
    np.testing.assert_allclose(norm.mean.numpy(), x.mean(axis=0), rtol=1e-12)
    np.testing.assert_allclose(norm.var.numpy(), x.var(axis=0), rtol=1e-9, atol=1e-12)
    out = norm(torch.tensor([[3.0, 3.0, 3.0, 8.0]]))
    assert abs(float(out[0, 0])) < 0.2 and float(out[0, 3]) == 5.0  # a moved constant is clipped
    with pytest.raises(ValueError, match="rows of 4 features"):
        norm.update(np.zeros((2, 3)))


def test_acting_never_updates_the_normalizer():
    network = _fitted(ActorCritic(SMALL, seed=6))
    before = {k: v.clone() for k, v in network.state_dict().items()}
    policy = LearnedPolicy(network, CheckpointMeta(network=SMALL, history_length=2))
    for _ in range(5):
        policy.act(np.ones(OBS, np.float32), True, np.random.default_rng(0), privileged=np.ones(PRIV, np.float32))
    for k, v in network.state_dict().items():
        assert torch.equal(v, before[k]), k


def test_normalizer_round_trip_through_the_checkpoint(tmp_path):
    network = _fitted(ActorCritic(SMALL, seed=7))
    meta = CheckpointMeta(network=SMALL, history_length=2, policy_version=3)
    path = LearnedPolicy(network, meta).save_checkpoint(tmp_path / "p.safetensors")
    loaded, _ = load_checkpoint(path)
    for name in ("obs_norm.mean", "obs_norm.var", "obs_norm.count", "priv_norm.mean", "priv_norm.var"):
        torch.testing.assert_close(loaded.state_dict()[name], network.state_dict()[name], rtol=0, atol=0)
    assert loaded.state_dict()["obs_norm.mean"].dtype == torch.float64
    obs, priv = torch.randn(4, OBS) * 3 + 2, torch.randn(4, PRIV)
    with torch.no_grad():
        torch.testing.assert_close(loaded.logits(obs), network.logits(obs), rtol=0, atol=0)
        torch.testing.assert_close(loaded.value(obs, priv), network.value(obs, priv), rtol=0, atol=0)
        assert not torch.allclose(network.logits(obs), ActorCritic(SMALL, seed=7).logits(obs))  # it normalises
    header = json.loads(safetensors.safe_open(str(path), "pt").metadata()["agentic_exec"])
    assert header["format_version"] == 2
    old = tmp_path / "v1.safetensors"
    safetensors.torch.save_file(
        safetensors.torch.load_file(str(path)), str(old), {"agentic_exec": json.dumps({**header, "format_version": 1})}
    )
    with pytest.raises(CheckpointError, match="version 1; this code reads 'agentic-exec/agentic-policy' version 2"):
        load_checkpoint(old)


def test_batch_diagnostics_per_mode_outcomes_and_the_critics_use_of_privileged_input():
    network = ActorCritic(SMALL, seed=4)
    batch = _random_batch(network)
    modes = batch.modes.numpy()
    diag = batch_diagnostics(network, batch, ["success", "timeout", "timeout", "cut"], torch.Generator().manual_seed(0))
    for mode, name in enumerate(("execute", "retry", "repair", "reset")):
        chosen = modes == mode
        assert diag[f"diag/share_{name}"] == pytest.approx(chosen.mean())
        if chosen.any():
            assert diag[f"diag/adv_{name}"] == pytest.approx(float(batch.advantages[chosen].mean()))
            assert diag[f"diag/return_{name}"] == pytest.approx(float(batch.returns[chosen].mean()))
    assert diag["diag/outcome_timeout"] == 0.5 and diag["diag/outcome_cut"] == 0.25
    assert diag["diag/outcome_failure"] == 0.0
    assert diag["diag/privileged_use"] > 0.0
    # a critic whose privileged weights are zero does not use the privileged input
    with torch.no_grad():
        first = next(m for m in network.critic if isinstance(m, torch.nn.Linear))
        first.weight[:, OBS:] = 0.0
    assert batch_diagnostics(network, batch, ["cut"], torch.Generator())["diag/privileged_use"] == 0.0

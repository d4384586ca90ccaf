"""PPO for the agentic policy: configuration, GAE, the clipped losses and one update (docs/training.md).

Pure torch/numpy, no I/O, no gRPC: the trainer service calls these functions. One training
iteration, in this order:

    episodes = ...                                    # decisions sampled by LearnedPolicy.act
    network.update_normalizer(obs, privileged)        # all raw inputs of the batch
    batch = make_batch(episodes, network, reward_config, ppo_config)
    metrics = ppo_update(network, optimizer, batch, ppo_config, generator)
    save_checkpoint(network, meta, path)              # the workers' next policy

The normaliser is updated before the update, so PPO's clipping and its KL figures cover the
whole change from the policy that collected the batch to the one published after it (the
statistics shift included). The log-probabilities in `Episode` must be those of the policy that
sampled the decisions (LearnedPolicy.act returns them); `ActorCritic.evaluate` recomputes them
identically, so with unchanged statistics the first ratio is exactly 1.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch
from torch import nn

from agentic_exec.config import Config
from agentic_exec.contract import N_MODES
from agentic_exec.method.network import ActorCritic
from agentic_exec.method.rewards import Outcome, RewardConfig, episode_rewards


class PPOConfig(Config):
    """PPO's constants. The first five are fixed by the method; the rest are ours (reasons below)."""

    learning_rate: float = 1e-4
    """Adam step size (method). Constant: no annealing, the trainer runs open-ended."""
    gamma: float = 0.99
    """Discount per decision (method): a horizon of ~100 decisions, one LIBERO episode."""
    clip_coef: float = 0.2
    """Surrogate clipping range epsilon (method)."""
    value_coef: float = 0.1
    """Weight of the value loss (method). The value loss is the plain mean squared error."""
    entropy_coef: float = 0.01
    """Weight of the entropy bonus (method): keeps the rare recovery modes explored."""
    gae_lambda: float = 0.95
    """GAE lambda: the usual bias/variance trade-off; with sparse terminal rewards a high lambda
    carries the outcome back over the ~20 decisions in which a recovery decides it."""
    update_epochs: int = 16
    """Passes over each batch. Each decision costs K simulator steps, so data is dear and is
    reused; at lr 1e-4 even 16 passes keep approx_kl near 0.001 per update (docs/training.md)."""
    num_minibatches: int = 4
    """Shuffled minibatches per epoch; the minibatch size is ceil(N / num_minibatches) so
    batches of whole episodes (N varies) need no padding."""
    batch_decisions: int = 4096
    """Decisions the trainer gathers before an update (whole episodes: it stops at the first
    episode end past this). ~40-80 LIBERO episodes: enough that the rare RETRY/REPAIR decisions
    of a batch are not a handful."""
    max_grad_norm: float = 0.5
    """Global gradient-norm clip: one rare huge advantage must not throw the policy."""
    normalize_advantages: bool = True
    """Advantages are standardised per minibatch: the loss scale does not depend on how large
    the returns of this task are, which keeps lr 1e-4 meaningful across suites."""
    target_kl: float | None = None
    """If set, the update stops at the first minibatch whose approx_kl exceeds it. Off by
    default: clipping alone bounds the step at this learning rate; a safety valve for ablations."""
    initial_mode_probs: tuple[float, ...] = (0.85, 0.07, 0.07, 0.01)
    """The untrained actor's distribution over (EXECUTE, RETRY, REPAIR, RESET), set through its
    output bias by `apply_mode_prior`. A uniform start RESETs a quarter of the time, so almost no
    episode lasts long enough to succeed and RESET looks best; starting close to always-execute
    (which the frozen policy makes a fair policy) keeps episodes whole while still trying each
    recovery a few times per episode."""
    adam_eps: float = 1e-5
    """Adam's epsilon; 1e-5 rather than torch's 1e-8 as PPO implementations use, so parameters
    with tiny second moments do not take huge steps."""

    def check(self) -> list[str]:
        problems = []
        if not self.learning_rate > 0:
            problems.append(f"learning_rate={self.learning_rate} must be > 0")
        for name in ("gamma", "gae_lambda"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                problems.append(f"{name}={getattr(self, name)} must be in [0, 1]")
        if not self.clip_coef > 0:
            problems.append(f"clip_coef={self.clip_coef} must be > 0")
        for name in ("value_coef", "entropy_coef"):
            if getattr(self, name) < 0:
                problems.append(f"{name}={getattr(self, name)} must be >= 0")
        for name in ("update_epochs", "num_minibatches", "batch_decisions"):
            if getattr(self, name) < 1:
                problems.append(f"{name}={getattr(self, name)} must be >= 1")
        if not self.max_grad_norm > 0 or not self.adam_eps > 0:
            problems.append(f"max_grad_norm={self.max_grad_norm} and adam_eps={self.adam_eps} must be > 0")
        if self.target_kl is not None and not self.target_kl > 0:
            problems.append(f"target_kl={self.target_kl} must be > 0 or None")
        probs = self.initial_mode_probs
        if len(probs) != N_MODES or min(probs) <= 0 or abs(sum(probs) - 1.0) > 1e-6:
            problems.append(f"initial_mode_probs={probs} must be {N_MODES} positive probabilities summing to 1")
        return problems

    def optimizer(self, network: nn.Module) -> torch.optim.Adam:
        """The optimiser this config means: Adam over all parameters (actor and critic)."""
        return torch.optim.Adam(network.parameters(), lr=self.learning_rate, eps=self.adam_eps)


def apply_mode_prior(network: ActorCritic, probs) -> None:
    """Set the actor's output bias to log(probs) (its weights are near zero at initialisation,
    output gain 0.01), so an untrained network's modes follow `probs`. Call once, on version 0."""
    probs = torch.as_tensor(probs, dtype=torch.float32)
    with torch.no_grad():
        network.actor[-1].bias.copy_(torch.log(probs / probs.sum()))


# --- advantages ---------------------------------------------------------------------------------


def compute_gae(rewards, values, terminated, truncated, bootstrap_values, gamma: float, lam: float):
    """Generalised advantage estimates over a flat batch of whole episodes laid end to end.

    All arguments are arrays [N]. An episode ends at every t with terminated[t] or truncated[t];
    the last entry must be one. At a terminated t the future is worth 0 (terminated wins when both
    are set); at a truncated t it is bootstrap_values[t], the critic's value of the state after
    decision t (entries at other t are ignored, NaN is fine there). Returns float64 arrays
    (advantages, returns), returns = advantages + values: the critic's targets."""
    rewards, values, bootstrap = (
        np.asarray(a, dtype=np.float64).reshape(-1) for a in (rewards, values, bootstrap_values)
    )
    terminated, truncated = (np.asarray(a, dtype=bool).reshape(-1) for a in (terminated, truncated))
    n = rewards.shape[0]
    if any(a.shape[0] != n for a in (values, bootstrap, terminated, truncated)):
        raise ValueError("compute_gae needs rewards, values, flags and bootstrap_values of one length")
    if n and not (terminated[-1] or truncated[-1]):
        raise ValueError("the batch's last decision must end an episode (terminated or truncated)")
    advantages = np.zeros(n, dtype=np.float64)
    last_gae = 0.0
    for t in reversed(range(n)):
        if terminated[t]:
            next_value, next_gae = 0.0, 0.0
        elif truncated[t]:
            next_value, next_gae = bootstrap[t], 0.0
        else:  # the next entry is this episode's next decision
            next_value, next_gae = values[t + 1], last_gae
        delta = rewards[t] + gamma * next_value - values[t]
        last_gae = delta + gamma * lam * next_gae
        advantages[t] = last_gae
    return advantages, advantages + values


def explained_variance(values, returns) -> float:
    """1 - Var(returns - values) / Var(returns): 1 is a perfect critic, 0 no better than the mean,
    negative worse. NaN when the returns do not vary."""
    values, returns = np.asarray(values, dtype=np.float64), np.asarray(returns, dtype=np.float64)
    var = returns.var()
    return float("nan") if var == 0 else float(1.0 - (returns - values).var() / var)


# --- losses -------------------------------------------------------------------------------------


@dataclass(frozen=True)
class PPOLosses:
    """One minibatch's loss terms (0-d tensors); `loss` carries the gradient, the others are detached."""

    loss: torch.Tensor
    policy_loss: torch.Tensor
    value_loss: torch.Tensor
    entropy: torch.Tensor
    approx_kl: torch.Tensor
    clipfrac: torch.Tensor


def normalize(advantages: torch.Tensor, eps: float = 1e-8) -> torch.Tensor:
    """Standardised advantages (mean 0, std 1; unbiased std as torch computes it). A single
    entry has no spread: it is only centred, i.e. becomes 0."""
    if advantages.numel() < 2:
        return advantages - advantages.mean()
    return (advantages - advantages.mean()) / (advantages.std() + eps)


def ppo_losses(new_log_prob, old_log_prob, advantages, new_value, returns, entropy, cfg: PPOConfig) -> PPOLosses:
    """PPO's minibatch loss, all inputs [B] tensors:

    policy_loss = mean(max(-A r, -A clip(r, 1 - eps, 1 + eps))),  r = exp(new_log_prob - old_log_prob)
    value_loss  = mean((new_value - returns)^2)
    loss        = policy_loss + value_coef value_loss - entropy_coef mean(entropy)

    A is `advantages`, standardised first when cfg.normalize_advantages. approx_kl is the
    estimator mean((r - 1) - log r) of KL(old || new) (unbiased, never negative); clipfrac the
    share of decisions whose |r - 1| exceeds clip_coef."""
    log_ratio = new_log_prob - old_log_prob
    ratio = log_ratio.exp()
    adv = normalize(advantages) if cfg.normalize_advantages else advantages
    unclipped = -adv * ratio
    clipped = -adv * ratio.clamp(1.0 - cfg.clip_coef, 1.0 + cfg.clip_coef)
    policy_loss = torch.max(unclipped, clipped).mean()
    value_loss = (new_value - returns).square().mean()
    entropy_mean = entropy.mean()
    loss = policy_loss + cfg.value_coef * value_loss - cfg.entropy_coef * entropy_mean
    with torch.no_grad():
        approx_kl = ((ratio - 1.0) - log_ratio).mean()
        clipfrac = ((ratio - 1.0).abs() > cfg.clip_coef).float().mean()
    return PPOLosses(loss, policy_loss.detach(), value_loss.detach(), entropy_mean.detach(), approx_kl, clipfrac)


# --- batches ------------------------------------------------------------------------------------


@dataclass
class Episode:
    """One episode's decisions as the trainer receives them (arrays over its T decisions)."""

    obs: np.ndarray
    """Raw actor observations [T, obs_dim] (float32), as the policy saw them."""
    modes: np.ndarray
    """Chosen modes [T] (ints of ExecutionMode)."""
    log_probs: np.ndarray
    """Log-probabilities [T] of those modes under the policy that chose them."""
    outcome: Outcome | str
    """How the episode ended (rewards.Outcome)."""
    privileged: np.ndarray | None = None
    """Critic-only inputs [T, P]; None when the network has P = 0."""
    final_obs: np.ndarray | None = None
    """The observation after the last decision [obs_dim]: needed (for the bootstrap) when outcome is "cut"."""
    final_privileged: np.ndarray | None = None
    """Its privileged vector [P], when the network has P > 0 and outcome is "cut"."""

    def __len__(self) -> int:
        return int(np.asarray(self.modes).shape[0])


@dataclass(frozen=True)
class PPOBatch:
    """What `ppo_update` consumes; tensors over N decisions (float32 unless noted)."""

    obs: torch.Tensor
    """[N, obs_dim] raw actor observations."""
    privileged: torch.Tensor
    """[N, P] raw privileged inputs (P may be 0)."""
    modes: torch.Tensor
    """[N] int64."""
    log_probs: torch.Tensor
    """[N] behaviour log-probabilities."""
    values: torch.Tensor
    """[N] critic values when the batch was made (GAE's baseline; explained variance)."""
    advantages: torch.Tensor
    """[N]"""
    returns: torch.Tensor
    """[N] advantages + values: the critic's targets."""

    def __post_init__(self) -> None:
        n = self.obs.shape[0]
        if self.obs.ndim != 2 or self.privileged.ndim != 2 or self.privileged.shape[0] != n:
            raise ValueError(
                f"obs {tuple(self.obs.shape)} and privileged {tuple(self.privileged.shape)} must be [N, *]"
            )
        for name in ("modes", "log_probs", "values", "advantages", "returns"):
            if tuple(getattr(self, name).shape) != (n,):
                raise ValueError(f"{name} has shape {tuple(getattr(self, name).shape)}, expected ({n},)")

    def __len__(self) -> int:
        return int(self.obs.shape[0])


def _f32(a) -> torch.Tensor:
    return torch.as_tensor(np.asarray(a, dtype=np.float32))


def make_batch(episodes: list[Episode], network: ActorCritic, rewards: RewardConfig, cfg: PPOConfig) -> PPOBatch:
    """Rewards (rewards.py), the critic's values (the current `network`, privileged input
    included), GAE and returns for `episodes`, laid end to end in the given order."""
    if not episodes:
        raise ValueError("make_batch needs at least one episode")
    p = network.config.privileged_dim
    for i, e in enumerate(episodes):
        n_obs, n_lp = np.asarray(e.obs).size, np.asarray(e.log_probs).size
        if n_obs != len(e) * network.config.obs_dim or n_lp != len(e):
            raise ValueError(
                f"episode {i}: {len(e)} modes need {len(e)} observations of {network.config.obs_dim} and "
                f"{len(e)} log-probs (got {n_obs} obs values, {n_lp} log-probs)"
            )
    obs = np.concatenate([np.asarray(e.obs, dtype=np.float32).reshape(len(e), -1) for e in episodes])
    priv = np.zeros((obs.shape[0], p), dtype=np.float32)
    if p:
        if any(e.privileged is None for e in episodes):
            raise ValueError(f"the critic needs privileged inputs ({p} features) for every episode")
        priv = np.concatenate([np.asarray(e.privileged, dtype=np.float32).reshape(len(e), p) for e in episodes])
    flags = [episode_rewards(e.modes, e.outcome, rewards) for e in episodes]
    with torch.no_grad():
        values = network.value(_f32(obs), _f32(priv) if p else None).double().numpy()
        bootstrap = np.full(obs.shape[0], np.nan)
        ends = np.cumsum([len(e) for e in episodes]) - 1
        for end, e, f in zip(ends, episodes, flags, strict=True):
            if f.truncated[-1]:
                if e.final_obs is None or (p and e.final_privileged is None):
                    raise ValueError("a cut episode needs final_obs (and final_privileged) to bootstrap from")
                fp = _f32(e.final_privileged).reshape(1, p) if p else None
                bootstrap[end] = float(network.value(_f32(e.final_obs).reshape(1, -1), fp)[0])
    advantages, returns = compute_gae(
        np.concatenate([f.rewards for f in flags]),
        values,
        np.concatenate([f.terminated for f in flags]),
        np.concatenate([f.truncated for f in flags]),
        bootstrap,
        cfg.gamma,
        cfg.gae_lambda,
    )
    return PPOBatch(
        obs=_f32(obs),
        privileged=_f32(priv),
        modes=torch.as_tensor(np.concatenate([np.asarray(e.modes, dtype=np.int64) for e in episodes])),
        log_probs=_f32(np.concatenate([np.asarray(e.log_probs).reshape(-1) for e in episodes])),
        values=_f32(values),
        advantages=_f32(advantages),
        returns=_f32(returns),
    )


# --- diagnostics --------------------------------------------------------------------------------


def batch_diagnostics(network: ActorCritic, batch: PPOBatch, outcomes, generator: torch.Generator) -> dict[str, float]:
    """What a batch says about why learning is slow or one-sided (docs/training.md, Diagnostics),
    measured before the update:

    - per mode: the share of decisions that sampled it (`diag/share_<mode>`) and the mean raw
      advantage, value and return of those decisions (`diag/adv_<mode>`, ...; absent when no
      decision chose the mode), so one sees whether RETRY/REPAIR/RESET are tried and what they pay;
    - `diag/outcome_<outcome>`: the share of episodes that ended each way (a "cut" is bootstrapped,
      everything else terminal);
    - `diag/privileged_use`: the mean |change| of the critic's value when each decision's privileged
      vector is swapped for another decision's of the batch (0: the critic ignores it), beside
      `diag/value_std`, the spread of its values, for scale.
    """
    from agentic_exec.contract import ExecutionMode

    metrics: dict[str, float] = {}
    modes = batch.modes.numpy()
    for mode in ExecutionMode:
        chosen = modes == mode
        name = mode.name.lower()
        metrics[f"diag/share_{name}"] = float(chosen.mean())
        if chosen.any():
            metrics[f"diag/adv_{name}"] = float(batch.advantages.numpy()[chosen].mean())
            metrics[f"diag/value_{name}"] = float(batch.values.numpy()[chosen].mean())
            metrics[f"diag/return_{name}"] = float(batch.returns.numpy()[chosen].mean())
    outcomes = [Outcome(o) for o in outcomes]
    for outcome in Outcome:
        metrics[f"diag/outcome_{outcome.value}"] = float(np.mean([o is outcome for o in outcomes]))
    metrics["diag/value_std"] = float(batch.values.std()) if len(batch) > 1 else 0.0
    if network.config.privileged_dim and len(batch) > 1:
        swapped = batch.privileged[torch.randperm(len(batch), generator=generator)]
        with torch.no_grad():
            moved = network.value(batch.obs, swapped) - network.value(batch.obs, batch.privileged)
        metrics["diag/privileged_use"] = float(moved.abs().mean())
    return metrics


# --- the update ---------------------------------------------------------------------------------


def ppo_update(
    network: ActorCritic,
    optimizer: torch.optim.Optimizer,
    batch: PPOBatch,
    cfg: PPOConfig,
    generator: torch.Generator,
) -> dict[str, float]:
    """`cfg.update_epochs` passes over `batch` in `cfg.num_minibatches` shuffled minibatches
    (order drawn from `generator`), one clipped-gradient optimiser step each; stops early when
    `cfg.target_kl` is set and exceeded. Returns the metrics, averaged over the minibatches run:
    losses/policy_loss, losses/value_loss, losses/entropy, losses/approx_kl, losses/clipfrac,
    losses/grad_norm (before clipping), losses/explained_variance (batch values vs returns),
    ppo/minibatches (steps taken) and ppo/early_stop (1.0 if target_kl stopped it)."""
    n = len(batch)
    if n == 0:
        raise ValueError("ppo_update needs a non-empty batch")
    minibatch = math.ceil(n / cfg.num_minibatches)
    priv = batch.privileged if network.config.privileged_dim else None
    sums = dict.fromkeys(("policy_loss", "value_loss", "entropy", "approx_kl", "clipfrac", "grad_norm"), 0.0)
    steps, early_stop = 0, False
    network.train()
    for _ in range(cfg.update_epochs):
        order = torch.randperm(n, generator=generator)
        for start in range(0, n, minibatch):
            idx = order[start : start + minibatch]
            new_log_prob, entropy, new_value = network.evaluate(
                batch.obs[idx], batch.modes[idx], None if priv is None else priv[idx]
            )
            terms = ppo_losses(
                new_log_prob, batch.log_probs[idx], batch.advantages[idx], new_value, batch.returns[idx], entropy, cfg
            )
            optimizer.zero_grad(set_to_none=True)
            terms.loss.backward()
            grad_norm = nn.utils.clip_grad_norm_(network.parameters(), cfg.max_grad_norm)
            optimizer.step()
            steps += 1
            for name in ("policy_loss", "value_loss", "entropy", "approx_kl", "clipfrac"):
                sums[name] += float(getattr(terms, name))
            sums["grad_norm"] += float(grad_norm)
            # the KL of this minibatch was measured before its step; past the target, stop here
            if cfg.target_kl is not None and float(terms.approx_kl) > cfg.target_kl:
                early_stop = True
                break
        if early_stop:
            break
    network.eval()
    metrics = {f"losses/{name}": total / steps for name, total in sums.items()}
    metrics["losses/explained_variance"] = explained_variance(batch.values.numpy(), batch.returns.numpy())
    metrics["ppo/minibatches"] = float(steps)
    metrics["ppo/early_stop"] = float(early_stop)
    return metrics

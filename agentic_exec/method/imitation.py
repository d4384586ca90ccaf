"""A warm start for PPO: the actor imitates a teacher's decisions from the deployable inputs, the
critic regresses the returns those decisions earned (docs/training.md, Warm start).

The teacher is the oracle, which decides on privileged simulator facts; the student's actor sees
only its own observation (the history rows), so it learns which observable patterns precede the
teacher's recoveries, as a privileged teacher trains a deployable student in locomotion. The critic
keeps its privileged input. Pure torch/numpy; `imitate` is one call over a whole data set.

Class weights: a teacher EXECUTEs at almost every decision, so plain cross-entropy would learn
always-execute. Each mode's loss is weighted by freq^-class_weight_power (normalised so the
weights average 1 over the data): power 1 balances the modes fully (every rare recovery pulled up
to the teacher's EXECUTE mass, many false alarms), 0 is plain imitation; 0.5 is the middle.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
import torch
from torch import nn

from agentic_exec.config import Config
from agentic_exec.contract import N_MODES, ExecutionMode
from agentic_exec.method.network import ActorCritic
from agentic_exec.method.rewards import Outcome, RewardConfig, episode_rewards


class ImitationConfig(Config):
    """Constants of the warm start."""

    epochs: int = 60
    """Passes over the teacher's decisions (a few thousand: cheap next to collecting them)."""
    minibatch: int = 256
    """Decisions per optimiser step."""
    learning_rate: float = 1e-3
    """Adam step size; larger than PPO's, this is supervised learning on a fixed set."""
    class_weight_power: float = 0.5
    """Mode weights freq^-power (module docstring)."""
    value_coef: float = 0.5
    """Weight of the critic's squared error beside the actor's cross-entropy."""
    weight_decay: float = 0.0
    """AdamW's decoupled weight decay (0: plain Adam)."""

    def check(self) -> list[str]:
        problems = []
        if self.epochs < 1 or self.minibatch < 1:
            problems.append(f"epochs={self.epochs} and minibatch={self.minibatch} must be >= 1")
        if not self.learning_rate > 0 or self.value_coef < 0 or self.weight_decay < 0:
            problems.append(
                f"learning_rate={self.learning_rate} must be > 0, value_coef={self.value_coef} and "
                f"weight_decay={self.weight_decay} >= 0"
            )
        if not 0.0 <= self.class_weight_power <= 1.0:
            problems.append(f"class_weight_power={self.class_weight_power} must be in [0, 1]")
        return problems


def discounted_returns(modes, outcome: Outcome | str, rewards: RewardConfig, gamma: float) -> np.ndarray:
    """Monte Carlo returns of one episode's decisions under the trainer's rewards; a cut episode's
    unknown future counts as 0 (teacher data is whole episodes, this is only the rare cut one)."""
    r = episode_rewards(modes, outcome, rewards).rewards
    out = np.zeros_like(r)
    running = 0.0
    for t in reversed(range(len(r))):
        running = r[t] + gamma * running
        out[t] = running
    return out


def class_weights(modes: np.ndarray, power: float) -> np.ndarray:
    """Per-mode loss weights [N_MODES] (0 for a mode the data never shows)."""
    counts = np.bincount(np.asarray(modes, dtype=np.int64), minlength=N_MODES).astype(np.float64)
    freq = counts / counts.sum()
    weights = np.where(counts > 0, np.power(np.maximum(freq, 1e-12), -power), 0.0)
    return weights / (weights * freq).sum()  # average weight over the data is 1


def imitate(
    network: ActorCritic,
    obs: np.ndarray,
    privileged: np.ndarray | None,
    modes: np.ndarray,
    returns: np.ndarray,
    cfg: ImitationConfig,
    generator: torch.Generator,
) -> dict[str, float]:
    """Fit `network` (normaliser included) to the teacher's decisions: actor to `modes` [N],
    critic to `returns` [N], from raw `obs` [N, D] and `privileged` [N, P]. Returns metrics:
    imitation/loss, imitation/value_loss, per mode the teacher's share and the student's recall
    (greedy mode == teacher's, over that mode's decisions) and precision."""
    obs_t = torch.as_tensor(np.asarray(obs, dtype=np.float32))
    modes_t = torch.as_tensor(np.asarray(modes, dtype=np.int64))
    returns_t = torch.as_tensor(np.asarray(returns, dtype=np.float32))
    p = network.config.privileged_dim
    priv_t = torch.as_tensor(np.asarray(privileged, dtype=np.float32)) if p else None
    n = obs_t.shape[0]
    if n == 0 or modes_t.shape != (n,) or returns_t.shape != (n,):
        raise ValueError(f"imitate needs N > 0 observations with N modes and returns (got {n}, {tuple(modes_t.shape)})")
    network.update_normalizer(obs_t.numpy(), priv_t.numpy() if p else None)
    weight = torch.as_tensor(class_weights(modes_t.numpy(), cfg.class_weight_power), dtype=torch.float32)
    optimizer = torch.optim.AdamW(network.parameters(), lr=cfg.learning_rate, weight_decay=cfg.weight_decay)
    network.train()
    loss = value_loss = torch.zeros(())
    for _ in range(cfg.epochs):
        order = torch.randperm(n, generator=generator)
        for start in range(0, n, cfg.minibatch):
            idx = order[start : start + cfg.minibatch]
            logits = network.logits(obs_t[idx])
            actor_loss = nn.functional.cross_entropy(logits, modes_t[idx], weight=weight)
            value = network.value(obs_t[idx], None if priv_t is None else priv_t[idx])
            value_loss = (value - returns_t[idx]).square().mean()
            loss = actor_loss + cfg.value_coef * value_loss
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            nn.utils.clip_grad_norm_(network.parameters(), 1.0)
            optimizer.step()
    network.eval()
    with torch.no_grad():
        chosen = network.logits(obs_t).argmax(-1).numpy()
    truth = modes_t.numpy()
    metrics = {
        "imitation/loss": float(loss.detach()),
        "imitation/value_loss": float(value_loss.detach()),
        "imitation/decisions": n,
    }
    for mode in ExecutionMode:
        name = mode.name.lower()
        taught, picked = truth == mode, chosen == mode
        metrics[f"imitation/share_{name}"] = float(taught.mean())
        if taught.any():
            metrics[f"imitation/recall_{name}"] = float((picked & taught).sum() / taught.sum())
        if picked.any():
            metrics[f"imitation/precision_{name}"] = float((picked & taught).sum() / picked.sum())
    metrics["imitation/accuracy"] = float((chosen == truth).mean())
    return {k: v for k, v in metrics.items() if not (isinstance(v, float) and math.isnan(v))}


def episode_returns(
    episodes: Sequence, outcome_of, rewards: RewardConfig, gamma: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray | None, np.ndarray]:
    """Stack teacher episodes (objects with obs, privileged, modes) into (obs, modes, privileged,
    returns); `outcome_of(episode)` names each one's Outcome."""
    obs = np.concatenate([e.obs for e in episodes])
    modes = np.concatenate([e.modes for e in episodes])
    privileged = np.concatenate([e.privileged for e in episodes]) if episodes[0].privileged is not None else None
    # the critic learns what the episode earned: the modes carried out, not the labels
    returns = np.concatenate([discounted_returns(executed_modes(e), outcome_of(e), rewards, gamma) for e in episodes])
    return obs, modes, privileged, returns


def executed_modes(episode) -> np.ndarray:
    """The modes an episode carried out (its `executed`, when it has one), which its rewards
    follow; its `modes` are the labels to imitate and may differ (DAgger)."""
    executed = getattr(episode, "executed", None)
    return episode.modes if executed is None else executed

"""A synthetic execution environment with the agentic policy's decision interface, whose best
policy is known: the learning test of PPO (docs/training.md, Synthetic learning test).

`SyntheticEnv` runs n episodes side by side (numpy, no simulator). At each decision the agentic
policy picks one of the 4 modes and the environment executes the next K = 5 low-level steps; the
actor observation is the last L = 20 steps as rows of [proprio 16, action 7, q_local, q_global],
oldest first, zeros before L steps exist, flattened: the layout of the real supervisor.

The task needs `task_decisions` nominally executed intervals (~50 decisions) within a budget of
100 decisions. During a nominal interval a fault may begin:

- slip (visible in q_local, which drops to ~0.3): only RETRY clears it.
- jam (visible in q_global, which drops to ~0.35, together with a contact-like flag in
  proprio: the gripper's fingers squeezed shut, gripper_qpos ~0): only REPAIR clears it.

While a fault persists the arm makes no progress; after `fail_after` decisions that did not
clear it the episode fails. RETRY and REPAIR roll progress back (1 and 2 intervals), so a
recovery that was not needed costs its price and time. Distractors keep the rule from being a
single threshold: benign q_global dips without contact, and benign gripper squeezes with a normal
q_global, in ~5 % of nominal intervals each; EXECUTE is right for both. Rewards come from
rewards.py; the environment only reports each episode's Outcome.

The oracle (RETRY on a slip, REPAIR on a jam, EXECUTE otherwise) reads the hidden fault, which the
observation's newest row always shows, so a policy can match it from the observation alone.
`privileged()` gives the critic [progress, elapsed budget, slip, jam, fault age] fractions.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import torch

from agentic_exec.config import Config
from agentic_exec.contract import (
    DECISION_INTERVAL,
    HISTORY_LENGTH,
    N_MODES,
    ROW_ACTION,
    ROW_DIM,
    ROW_Q_GLOBAL,
    ROW_Q_LOCAL,
    STATE,
    ExecutionMode,
)
from agentic_exec.method.network import ActorCritic
from agentic_exec.method.ppo import Episode
from agentic_exec.method.rewards import Outcome, RewardConfig, episode_return

NOMINAL, SLIP, JAM = 0, 1, 2
PRIVILEGED_DIM = 5


class SyntheticConfig(Config):
    """The environment's constants (defaults: the learning test's)."""

    history_length: int = HISTORY_LENGTH
    """L: rows in the observation."""
    decision_interval: int = DECISION_INTERVAL
    """K: low-level steps per decision."""
    task_decisions: int = 50
    """Nominal intervals the task needs: ~50-60 decisions an episode under the oracle."""
    budget: int = 100
    """Decisions before a timeout."""
    onset_prob: float = 0.015
    """Chance per nominal interval that a fault begins: ~0.75 per episode, so always-execute
    succeeds about half the time, as the frozen policies do on LIBERO."""
    slip_share: float = 0.5
    """Share of faults that are slips (the rest are jams)."""
    fail_after: int = 4
    """Decisions that leave a fault in place before the episode fails."""
    retry_setback: int = 1
    """Intervals of progress a RETRY rolls back."""
    repair_setback: int = 2
    """Intervals of progress a REPAIR rolls back."""
    distractor_prob: float = 0.05
    """Chance per nominal interval of each benign look-alike (q_global dip; gripper squeeze)."""
    noise: float = 0.03
    """Standard deviation of the quality scores' noise."""

    def check(self) -> list[str]:
        ints = ("history_length", "decision_interval", "task_decisions", "budget", "fail_after")
        problems = [f"{name} must be >= 1" for name in ints if getattr(self, name) < 1]
        probs = ("onset_prob", "slip_share", "distractor_prob")
        problems += [f"{name} must be in [0, 1]" for name in probs if not 0 <= getattr(self, name) <= 1]
        if self.distractor_prob > 0.5 or self.retry_setback < 0 or self.repair_setback < 0 or self.noise < 0:
            problems.append("need distractor_prob <= 0.5 and setbacks, noise >= 0")
        return problems

    @property
    def obs_dim(self) -> int:
        return self.history_length * ROW_DIM


class SyntheticEnv:
    """`n_envs` episodes in lockstep. `reset()` starts all of them; `step(modes)` applies one
    decision to every episode still running (entries for finished ones are ignored) and returns
    (obs [n, L*25] float32, done [n], outcome per env: None while running)."""

    def __init__(self, config: SyntheticConfig, n_envs: int, seed: int):
        self.config, self.n_envs = config, int(n_envs)
        self.rng = np.random.default_rng(seed)
        self.reset()

    def reset(self) -> np.ndarray:
        n, cfg = self.n_envs, self.config
        self.progress = np.zeros(n, np.int64)
        self.t = np.zeros(n, np.int64)
        self.fault = np.zeros(n, np.int64)
        self.fault_age = np.zeros(n, np.int64)
        self.done = np.zeros(n, bool)
        self.outcome: list[Outcome | None] = [None] * n
        self.history = np.zeros((n, cfg.history_length, ROW_DIM), np.float32)
        # the frozen policy runs the first K steps before the first decision
        self._run_interval(np.ones(n, bool), np.zeros(n, bool), np.zeros(n, np.int64), np.zeros(n, np.int64))
        self.progress += 1
        return self.obs()

    def obs(self) -> np.ndarray:
        return self.history.reshape(self.n_envs, -1).copy()

    def privileged(self) -> np.ndarray:
        """The critic's extra input [n, 5]: progress, elapsed budget, slip, jam, fault age (fractions)."""
        cfg = self.config
        return np.stack(
            [
                self.progress / cfg.task_decisions,
                self.t / cfg.budget,
                self.fault == SLIP,
                self.fault == JAM,
                self.fault_age / cfg.fail_after,
            ],
            axis=1,
        ).astype(np.float32)

    def oracle_modes(self) -> np.ndarray:
        """The known best decision for each env: RETRY on a slip, REPAIR on a jam, else EXECUTE."""
        return np.select([self.fault == SLIP, self.fault == JAM], [ExecutionMode.RETRY, ExecutionMode.REPAIR], 0)

    def step(self, modes) -> tuple[np.ndarray, np.ndarray, list[Outcome | None]]:
        cfg, rng, n = self.config, self.rng, self.n_envs
        modes = np.asarray(modes, dtype=np.int64).reshape(n)
        active = ~self.done
        resets = active & (modes == ExecutionMode.RESET)
        alive = active & ~resets
        retry, repair = alive & (modes == ExecutionMode.RETRY), alive & (modes == ExecutionMode.REPAIR)
        cleared = (retry & (self.fault == SLIP)) | (repair & (self.fault == JAM))
        self.fault[cleared], self.fault_age[cleared] = NOMINAL, 0
        self.progress -= np.where(retry, cfg.retry_setback, 0) + np.where(repair, cfg.repair_setback, 0)
        np.maximum(self.progress, 0, out=self.progress)
        # a fault that this decision did not clear ages; old enough, the episode is lost
        faulty = alive & (self.fault != NOMINAL)
        self.fault_age[faulty] += 1
        failed = faulty & (self.fault_age >= cfg.fail_after)
        # only an EXECUTE on a nominal arm moves the task on
        moving = alive & (modes == ExecutionMode.EXECUTE) & (self.fault == NOMINAL)
        onset = alive & (self.fault == NOMINAL) & (rng.random(n) < cfg.onset_prob)
        kind = np.where(rng.random(n) < cfg.slip_share, SLIP, JAM)
        # in the first half of the interval: the next observation shows a new fault in >= 3 rows
        onset_step = rng.integers(0, cfg.decision_interval // 2 + 1, n)
        self._run_interval(moving, onset, np.where(onset, kind, NOMINAL), onset_step)
        self.progress += moving
        success = alive & ~failed & (self.progress >= cfg.task_decisions)
        onset &= ~success  # the task was done within the interval: the fault came too late to matter
        self.fault[onset], self.fault_age[onset] = kind[onset], 0
        self.t += alive
        timeout = alive & ~failed & ~success & (self.t >= cfg.budget)
        for mask, outcome in ((resets, Outcome.RESET), (failed, Outcome.FAILURE), (success, Outcome.SUCCESS)):
            for i in np.flatnonzero(mask):
                self.outcome[i] = outcome
        for i in np.flatnonzero(timeout):
            self.outcome[i] = Outcome.TIMEOUT
        self.done |= resets | failed | success | timeout
        return self.obs(), self.done.copy(), list(self.outcome)

    def _run_interval(self, moving, onset, onset_kind, onset_step) -> None:
        """Append the K rows of this interval to every env's history."""
        cfg, rng, n, k = self.config, self.rng, self.n_envs, self.config.decision_interval
        step = np.arange(k)[None, :]  # [1, K]
        started = onset[:, None] & (step >= onset_step[:, None])  # the new fault shows from its onset step
        fault = np.where(started, onset_kind[:, None], self.fault[:, None])  # [n, K]
        # the arm advances through the interval only while moving, and stops at a fault's onset
        stop = np.where(onset, onset_step, k)[:, None]
        frac = moving[:, None] * np.minimum(step + 1, stop) / k
        p = np.clip((self.progress[:, None] + frac) / cfg.task_decisions, 0.0, 1.0)  # task phase [n, K]
        distractor = rng.choice(3, size=n, p=[1 - 2 * cfg.distractor_prob, cfg.distractor_prob, cfg.distractor_prob])
        dip = (fault == JAM) | ((fault == NOMINAL) & (distractor[:, None] == 1))
        squeeze = (fault == JAM) | ((fault == NOMINAL) & (distractor[:, None] == 2))

        rows = np.zeros((n, k, ROW_DIM), np.float32)
        small = lambda *shape: rng.normal(0.0, 0.002, size=shape)  # noqa: E731
        rows[..., STATE["eef_pos"]] = np.stack([0.4 * p, 0.2 * np.sin(np.pi * p), 0.2 - 0.1 * p], -1) + small(n, k, 3)
        rows[..., STATE["eef_quat_xyzw"]] = np.array([0.0, 0.0, 0.0, 1.0]) + small(n, k, 4)
        holding = (p >= 0.3) & (p < 0.8)
        gap = np.where(squeeze, 0.0, np.where(holding, 0.02, 0.04))
        rows[..., STATE["gripper_qpos"]] = gap[..., None] + small(n, k, 2)
        joints = 0.5 * np.sin(2.0 * p[..., None] + 0.7 * np.arange(7)) + rng.normal(0.0, 0.01, size=(n, k, 7))
        rows[..., STATE["joint_pos"]] = joints
        command = np.stack([np.full_like(p, 0.4), 0.2 * np.pi * np.cos(np.pi * p), np.full_like(p, -0.1)], -1)
        action = np.zeros((n, k, 7))
        action[..., :3], action[..., 6] = command, np.where(holding, 1.0, -1.0)
        rows[..., ROW_ACTION] = action + rng.normal(0.0, 0.05, size=(n, k, 7))
        q_local = np.where(fault == SLIP, 0.3, 0.88) + rng.normal(0.0, cfg.noise, size=(n, k))
        q_global = np.where(dip, 0.35, 0.8) + rng.normal(0.0, cfg.noise, size=(n, k))
        rows[..., ROW_Q_LOCAL], rows[..., ROW_Q_GLOBAL] = np.clip(q_local, 0, 1), np.clip(q_global, 0, 1)
        self.history = np.concatenate([self.history[:, k:], rows], axis=1)


# --- policies and rollouts -------------------------------------------------------------------------

#: policy(obs [m, obs_dim], env, rows) -> modes [m] for the running envs `rows` of `env`.
PolicyFn = Callable[[np.ndarray, SyntheticEnv, np.ndarray], np.ndarray]


def sample_modes(network: ActorCritic, obs: np.ndarray, rng: np.random.Generator, explore: bool = True):
    """LearnedPolicy.act's rule for a batch: float32 log_softmax of the logits, then one uniform
    per row from `rng` mapped through the inverse CDF (explore) or the argmax. Row i draws the
    uniform that the i-th of len(obs) successive act() calls with `rng` would draw, so the two
    agree in modes and (to float rounding) log-probabilities. Returns (modes int64, log_probs float64)."""
    with torch.inference_mode():
        log_probs = torch.log_softmax(network.logits(torch.from_numpy(np.asarray(obs, np.float32))), dim=-1)
    log_probs = log_probs.numpy().astype(np.float64)
    if explore:
        cdf = np.cumsum(np.exp(log_probs), axis=1)
        u = rng.random(len(obs)) * cdf[:, -1]
        modes = np.minimum((cdf <= u[:, None]).sum(axis=1), N_MODES - 1)  # searchsorted(side="right") per row
    else:
        modes = log_probs.argmax(axis=1)
    return modes.astype(np.int64), log_probs[np.arange(len(obs)), modes]


def collect_episodes(
    env: SyntheticEnv, network: ActorCritic, rng: np.random.Generator, min_decisions: int = 1
) -> list[Episode]:
    """Whole episodes, sampled with `sample_modes` (explore), until at least `min_decisions`
    decisions are gathered (rounds of one episode per slot of `env`); returned as the trainer
    receives them from workers (privileged inputs included)."""
    episodes: list[Episode] = []
    while sum(len(e) for e in episodes) < min_decisions:
        episodes += _collect_round(env, network, rng)
    return episodes


def _collect_round(env: SyntheticEnv, network: ActorCritic, rng: np.random.Generator) -> list[Episode]:
    obs = env.reset()
    record: list[list] = [[] for _ in range(env.n_envs)]
    while not env.done.all():
        running = np.flatnonzero(~env.done)
        priv = env.privileged()[running]
        modes, log_probs = sample_modes(network, obs[running], rng)
        for j, i in enumerate(running):
            record[i].append((obs[i], priv[j], modes[j], log_probs[j]))
        all_modes = np.zeros(env.n_envs, np.int64)
        all_modes[running] = modes
        obs, _, _ = env.step(all_modes)
    episodes = []
    for i, steps in enumerate(record):
        o, p, m, lp = (np.stack(col) for col in zip(*steps, strict=True))
        episodes.append(Episode(obs=o, modes=m, log_probs=lp, outcome=env.outcome[i], privileged=p))
    return episodes


def oracle(obs, env, rows):
    return env.oracle_modes()[rows]


def always_execute(obs, env, rows):
    return np.zeros(len(rows), np.int64)


def greedy(network: ActorCritic) -> PolicyFn:
    """The deployed learned policy (LearnedPolicy.act with explore=False) as a PolicyFn."""
    return lambda obs, env, rows: sample_modes(network, obs, None, explore=False)[0]


@dataclass(frozen=True)
class Evaluation:
    mean_return: float
    """Mean undiscounted episode return (rewards.py)."""
    success_rate: float
    mean_decisions: float
    mode_share: tuple[float, ...]
    """Share of decisions per ExecutionMode."""


def evaluate(
    policy: PolicyFn, config: SyntheticConfig, episodes: int, seed: int, rewards: RewardConfig | None = None
) -> Evaluation:
    """Roll `policy` out for `episodes` episodes (in slots of up to 100) from `seed`."""
    returns, successes, lengths, counts = [], 0, [], np.zeros(N_MODES)
    env, done_so_far = None, 0
    while done_so_far < episodes:
        env = SyntheticEnv(config, min(100, episodes - done_so_far), seed + done_so_far)
        obs, chosen = env.obs(), [[] for _ in range(env.n_envs)]
        while not env.done.all():
            running = np.flatnonzero(~env.done)
            modes = np.zeros(env.n_envs, np.int64)
            modes[running] = policy(obs[running], env, running)
            for i in running:
                chosen[i].append(modes[i])
            obs, _, _ = env.step(modes)
        for i, m in enumerate(chosen):
            returns.append(episode_return(m, env.outcome[i], rewards))
            successes += env.outcome[i] is Outcome.SUCCESS
            lengths.append(len(m))
            counts += np.bincount(m, minlength=N_MODES)
        done_so_far += env.n_envs
    share = tuple(float(c) for c in counts / counts.sum())
    return Evaluation(float(np.mean(returns)), successes / episodes, float(np.mean(lengths)), share)


def baselines(config: SyntheticConfig, episodes: int = 300, seed: int = 10_000) -> dict[str, Evaluation]:
    """The oracle's and always-execute's figures from fixed seeds: what a trained policy is
    compared with (defaults: the learning test's evaluation)."""
    return {
        "oracle": evaluate(oracle, config, episodes, seed),
        "always-execute": evaluate(always_execute, config, episodes, seed),
    }

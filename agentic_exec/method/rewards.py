"""The agentic policy's rewards, in one place (docs/training.md, Rewards).

Every decision (one per K low-level steps) pays the time penalty plus the cost of the mode it
chose; the decision that ends the episode also receives the outcome's reward:

    decision                      reward
    EXECUTE / RETRY / REPAIR      time_penalty + mode cost          (-0.02 + 0 / -0.1 / -0.3)
    RESET (always the last)       time_penalty + reset cost + failure (-0.02 - 0.5 - 1.0)
    last decision, success        ... + success                    (+1.0)
    last decision, failure        ... + failure                    (-1.0)
    last decision, timeout        ... + failure                    (-1.0: the budget ran out)
    last decision, cut            ... nothing more                 (the episode goes on)

`episode_rewards(modes, outcome)` turns one episode's decisions into per-decision rewards and the
`terminated` / `truncated` flags that GAE (agentic_exec/method/ppo.py) needs, and
`episode_outcome(reason, success, last_mode, timeout)` is the one mapping from how an episode
ended (`EndReason`) to its outcome. Only the trainer calls them for LIBERO episodes (its intake
and its PPO batch, with its own `RewardConfig` and timeout setting): supervisors send what
happened (modes, reason, success), never rewards.

- A step budget that ran out (`EndReason.BUDGET`) is a "cut" or a "timeout" as the trainer's
  `timeout` setting says (`TimeoutRule`): "bootstrap" (the default) or "failure".
- success, failure, reset and timeout are terminal: the return ends there, no bootstrap. A
  timeout is a failure of the task (evaluation counts it as one), so it is treated exactly as a
  failure: -1.0 and terminal. Adding -1.0 *and* bootstrapping from the state after the budget
  would count the end twice (the penalty says the episode is over, the bootstrap says it goes
  on); bootstrapping without the -1.0 would make the failure reward unreachable on LIBERO, where
  running out of budget is how a task fails. The critic cannot see the remaining budget in the
  actor observation; give it the elapsed fraction of the budget as privileged input so its
  targets stay predictable (the synthetic environment does).
- cut: the collector stopped in the middle of an episode (a rollout horizon, a worker shut
  down). Nothing has ended, so nothing is added and the last decision is `truncated`: GAE
  bootstraps from the critic's value of the observation after it.
- RESET ends the training episode and counts as a failure in evaluation, so it pays its cost
  plus the failure reward. With the cost alone (-0.52) a doomed episode would be cheaper to RESET
  than to fail (-1.02), and the policy would learn to hide failures behind RESETs; with both,
  RESET pays off only when it saves more time penalty than it costs, i.e. for an episode that is
  certainly lost with most of its budget still ahead.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from enum import StrEnum
from typing import Literal

import numpy as np

from agentic_exec.config import Config
from agentic_exec.contract import N_MODES, EndReason, ExecutionMode


class Outcome(StrEnum):
    """How an episode's last decision ended it (the values are what workers report)."""

    SUCCESS = "success"
    """The task was achieved."""
    FAILURE = "failure"
    """The task failed before the budget ran out (the environment says it cannot succeed)."""
    RESET = "reset"
    """The agentic policy chose RESET (its last decision)."""
    TIMEOUT = "timeout"
    """The step budget ran out without success: a failure, terminal."""
    CUT = "cut"
    """Collection stopped mid-episode: not terminal, GAE bootstraps."""


TERMINAL_OUTCOMES = frozenset({Outcome.SUCCESS, Outcome.FAILURE, Outcome.RESET, Outcome.TIMEOUT})

#: How the trainer counts an episode whose step budget ran out (TrainerSettings.timeout):
#: "bootstrap" makes it a cut (GAE bootstraps from the critic's value of its last state),
#: "failure" a timeout (terminal, the failure reward), as evaluation counts it.
TimeoutRule = Literal["bootstrap", "failure"]


def episode_outcome(reason: str, success: bool, last_mode: int, timeout: TimeoutRule) -> Outcome:
    """The outcome of an episode that ended for `reason` (an `EndReason`) with `success`, whose
    last decision chose `last_mode`; a budget that ran out counts as `timeout` says."""
    if reason == EndReason.BUDGET:
        return Outcome.CUT if timeout == "bootstrap" else Outcome.TIMEOUT
    if success:
        return Outcome.SUCCESS
    return Outcome.RESET if last_mode == ExecutionMode.RESET else Outcome.FAILURE


class RewardConfig(Config):
    """The reward constants. The defaults are the method's and should not be changed for
    reported runs; the fields exist so that tests and ablations can name them."""

    success: float = 1.0
    """Added to the last decision of a successful episode."""
    failure: float = -1.0
    """Added to the last decision of a failed, timed-out or RESET episode."""
    time_penalty: float = -0.02
    """Paid by every decision: finishing sooner is better, idling is not free."""
    execute_cost: float = 0.0
    """EXECUTE: letting the frozen policy run is the default and costs nothing extra."""
    retry_cost: float = -0.1
    """RETRY: a short rollback; the cheapest recovery."""
    repair_cost: float = -0.3
    """REPAIR: a longer rollback out of contact; dearer than RETRY, so it is used only when needed."""
    reset_cost: float = -0.5
    """RESET: gives the episode up (plus `failure`, see the module docstring)."""

    def check(self) -> list[str]:
        problems = []
        if not self.success > self.failure:
            problems.append(f"success ({self.success}) must exceed failure ({self.failure})")
        for name in ("time_penalty", "execute_cost", "retry_cost", "repair_cost", "reset_cost"):
            if getattr(self, name) > 0:
                problems.append(f"{name}={getattr(self, name)} must be <= 0 (a cost)")
        return problems

    def mode_cost(self, mode: int) -> float:
        """The cost of choosing `mode` (without time penalty or outcome)."""
        return (self.execute_cost, self.retry_cost, self.repair_cost, self.reset_cost)[ExecutionMode(mode)]

    def table(self) -> np.ndarray:
        """Per-mode decision reward (time penalty + mode cost) as float64 [N_MODES]."""
        return np.array([self.time_penalty + self.mode_cost(m) for m in range(N_MODES)], dtype=np.float64)


@dataclass(frozen=True)
class EpisodeRewards:
    """Per-decision arrays of one episode, each [T]."""

    rewards: np.ndarray
    """float64."""
    terminated: np.ndarray
    """bool; True only at the last decision of a terminal episode."""
    truncated: np.ndarray
    """bool; True only at the last decision of a cut episode."""


def episode_rewards(
    modes: Sequence[int] | np.ndarray, outcome: Outcome | str, config: RewardConfig | None = None
) -> EpisodeRewards:
    """Rewards and flags for one episode's decisions `modes` (in order) that ended with `outcome`.

    Raises ValueError for an empty episode, a mode outside ExecutionMode, a RESET anywhere but
    last, a last RESET with another outcome, or an outcome "reset" whose last mode is not RESET.
    """
    config = config or RewardConfig()
    outcome = Outcome(outcome)
    modes = np.asarray(modes, dtype=np.int64).reshape(-1)
    n = modes.shape[0]
    if n == 0:
        raise ValueError("an episode has at least one decision")
    if modes.min() < 0 or modes.max() >= N_MODES:
        raise ValueError(f"modes must be in 0..{N_MODES - 1}, got {sorted(set(modes.tolist()))}")
    resets = np.flatnonzero(modes == ExecutionMode.RESET)
    if resets.size and (resets.size > 1 or resets[0] != n - 1):
        raise ValueError(f"RESET ends the episode: it can only be the last decision (found at {resets.tolist()})")
    if (outcome is Outcome.RESET) != bool(resets.size):
        raise ValueError(f"outcome {outcome.value!r} with last mode {ExecutionMode(modes[-1]).name}: RESET <=> 'reset'")

    rewards = config.table()[modes]
    if outcome is Outcome.SUCCESS:
        rewards[-1] += config.success
    elif outcome in TERMINAL_OUTCOMES:  # failure, reset, timeout: the task failed
        rewards[-1] += config.failure
    terminated = np.zeros(n, dtype=bool)
    truncated = np.zeros(n, dtype=bool)
    if outcome in TERMINAL_OUTCOMES:
        terminated[-1] = True
    else:
        truncated[-1] = True
    return EpisodeRewards(rewards, terminated, truncated)


def episode_return(
    modes: Sequence[int] | np.ndarray, outcome: Outcome | str, config: RewardConfig | None = None
) -> float:
    """The undiscounted sum of `episode_rewards` (the figure learning curves report)."""
    return float(episode_rewards(modes, outcome, config).rewards.sum())

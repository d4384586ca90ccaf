"""Intake of finished training episodes: decoding, validation, de-duplication, staleness, and
the rewards.

Supervisors send what happened (the decisions' modes, why the episode ended, whether it
succeeded); the intake gives each episode its outcome (`rewards.episode_outcome`, with the
trainer's timeout setting) and its per-decision rewards (`rewards.episode_rewards`, with the
trainer's `RewardConfig`), the same ones the PPO batch is built from, so what the trainer logs
(`charts/episode_return`) is what it trains on.

An episode is accepted whole or not at all. It is refused (and counted by reason) when:
- "duplicate": its (worker id, sequence number) is not newer than the last one consumed from
  that worker (a worker runs its episodes one after another, so its numbers only grow; a
  retried submission or a replay after a restart is counted once);
- "generation": a decision was made by a policy of another trainer generation (a trainer that
  restarted bumps its generation; episodes collected under the old one are not on-policy);
- "stale": a decision's policy version is more than `max_lag` versions behind the current one
  (Sample Factory masks such samples, RLinf drops them; we drop the whole episode so that
  GAE never runs over a partial trajectory);
- "malformed": shapes, sizes, non-finite values, modes, an end reason or a RESET that do not fit,
  more decisions than `max_decisions`, or a task this trainer does not train (`task_id`). The
  trainer answers these with INVALID_ARGUMENT (trainer/service.py): input no honest supervisor
  sends. They are checked before anything is kept, so nothing of such an episode is learned.
"""

from __future__ import annotations

import threading
from dataclasses import dataclass

import numpy as np

from agentic_exec.contract import N_MODES, EndReason
from agentic_exec.method.rewards import Outcome, RewardConfig, TimeoutRule, episode_outcome, episode_rewards
from agentic_exec.suites import TaskSelectionError, parse_task_range
from agentic_exec.tensor import TensorError, decode_tensor
from agentic_exec.v1 import trainer_pb2

REASONS = ("duplicate", "generation", "stale", "malformed")
#: Longest worker id accepted: the intake remembers every worker's last sequence number.
MAX_WORKER_ID = 256


def task_filter(task_id: str):
    """A predicate on an episode's task id for a trainer of `task_id`: "" takes every task;
    "<suite>/<tasks>" (tasks as `parse_task_range` reads them; "all": every task of the suite)
    those tasks of that suite; any other text only itself."""
    if not task_id:
        return lambda _task: True
    suite, _, selection = task_id.partition("/")
    try:
        indices = set(parse_task_range(selection, n_tasks=10_000))
    except TaskSelectionError:
        return lambda task: task == task_id

    def accepts(task: str) -> bool:
        other, _, index = task.partition("/")
        return other == suite and index.isdigit() and int(index) in indices

    return accepts


@dataclass
class Episode:
    """One accepted episode as arrays, T decisions."""

    worker_id: str
    sequence: int
    obs: np.ndarray  # [T, D] float32
    privileged: np.ndarray  # [T, P] float32 (P may be 0)
    modes: np.ndarray  # [T] int64
    log_probs: np.ndarray  # [T] float32
    values: np.ndarray  # [T] float32
    rewards: np.ndarray  # [T] float64, the trainer's (`episode_rewards` of `outcome`)
    versions: np.ndarray  # [T] int64
    terminated: bool
    truncated: bool
    success: bool
    outcome: Outcome
    final_obs: np.ndarray  # [D]
    final_privileged: np.ndarray  # [P]
    steps: int
    recovery_steps: int
    reason: str = ""

    def __len__(self) -> int:
        return len(self.modes)


class EpisodeRefused(ValueError):
    """`reason` is one of REASONS."""

    def __init__(self, reason: str, detail: str):
        super().__init__(f"{reason}: {detail}")
        self.reason = reason


def decode_episode(
    message: trainer_pb2.TrainingEpisode,
    obs_dim: int,
    privileged_dim: int,
    rewards: RewardConfig,
    timeout: TimeoutRule,
    max_decisions: int = 4096,
) -> Episode:
    """Arrays of a TrainingEpisode, with its outcome and rewards as `rewards` and `timeout` make
    them; EpisodeRefused("malformed") when anything does not fit."""
    try:
        if not message.worker_id or len(message.worker_id) > MAX_WORKER_ID:
            raise ValueError(f"worker_id is empty or longer than {MAX_WORKER_ID} characters")
        if not message.decisions:
            raise ValueError("no decisions")
        if len(message.decisions) > max_decisions:
            raise ValueError(f"{len(message.decisions)} decisions, more than {max_decisions}")
        if message.steps < 0 or not 0 <= message.recovery_steps <= message.steps:
            raise ValueError(f"steps {message.steps}, recovery_steps {message.recovery_steps}")
        if message.reason not in tuple(EndReason):
            raise ValueError(f"reason {message.reason!r} is not one of {', '.join(EndReason)}")
        obs = np.stack(
            [
                decode_tensor(d.actor_observation, name="actor_observation", dtype=np.float32, shape=(obs_dim,))
                for d in message.decisions
            ]
        )
        priv = np.zeros((len(message.decisions), privileged_dim), dtype=np.float32)
        if privileged_dim:
            for i, d in enumerate(message.decisions):
                priv[i] = decode_tensor(d.privileged, name="privileged", dtype=np.float32, shape=(privileged_dim,))
        modes = np.array([d.mode for d in message.decisions], dtype=np.int64)
        if modes.min() < 0 or modes.max() >= N_MODES:
            raise ValueError(f"mode outside 0..{N_MODES - 1}")
        final_obs = decode_tensor(
            message.final_observation, name="final_observation", dtype=np.float32, shape=(obs_dim,)
        ).copy()
        final_priv = np.zeros(privileged_dim, dtype=np.float32)
        if privileged_dim and message.HasField("final_privileged"):
            final_priv = decode_tensor(
                message.final_privileged, name="final_privileged", dtype=np.float32, shape=(privileged_dim,)
            ).copy()
        floats = np.array([[d.log_prob, d.value] for d in message.decisions], dtype=np.float32)
        if not (np.isfinite(obs).all() and np.isfinite(priv).all() and np.isfinite(floats).all()):
            raise ValueError("non-finite values")
        outcome = episode_outcome(message.reason, message.success, int(modes[-1]), timeout)
        scored = episode_rewards(modes, outcome, rewards)  # ValueError for a RESET that does not fit
    except (TensorError, ValueError) as exc:
        raise EpisodeRefused("malformed", f"episode {message.episode_id[:100]!r}: {exc}") from None
    return Episode(
        worker_id=message.worker_id,
        sequence=int(message.sequence),
        obs=obs,
        privileged=priv,
        modes=modes,
        log_probs=floats[:, 0],
        values=floats[:, 1],
        rewards=scored.rewards,
        versions=np.array([d.policy_version for d in message.decisions], dtype=np.int64),
        terminated=bool(scored.terminated[-1]),
        truncated=bool(scored.truncated[-1]),
        success=message.success,
        outcome=outcome,
        final_obs=final_obs,
        final_privileged=final_priv,
        steps=message.steps,
        recovery_steps=message.recovery_steps,
        reason=message.reason,
    )


class EpisodeIntake:
    """Accepts episodes for the next update; thread-safe.

    `last_sequence` (worker id -> last sequence accepted) refuses duplicates; `consumed` (worker id
    -> last sequence an update used) is what a checkpoint saves, so a restarted trainer starts from
    it and never counts an episode twice (episodes accepted but not yet used when it died are
    lost, never doubled). `rewards` and `timeout` are the trainer's (`decode_episode`); an episode
    of a task `task_id` does not name (`task_filter`) or of more than `max_decisions` decisions is
    malformed."""

    def __init__(
        self,
        obs_dim: int,
        privileged_dim: int,
        rewards: RewardConfig,
        timeout: TimeoutRule,
        max_lag: int = 2,
        last_sequence: dict | None = None,
        task_id: str = "",
        max_decisions: int = 4096,
    ):
        self.obs_dim, self.privileged_dim, self.max_lag = obs_dim, privileged_dim, max_lag
        self.task_id, self.max_decisions, self._task_ok = task_id, max_decisions, task_filter(task_id)
        self.rewards, self.timeout = rewards, timeout
        self.last_sequence: dict[str, int] = dict(last_sequence or {})
        self.consumed: dict[str, int] = dict(last_sequence or {})
        self.dropped = dict.fromkeys(REASONS, 0)
        self._pending: list[Episode] = []
        self._lock = threading.Lock()

    def submit(self, message: trainer_pb2.TrainingEpisode, generation: int, version: int) -> Episode:
        """Accept `message` for the current (generation, version); raises EpisodeRefused."""
        try:
            if len(message.decisions) > self.max_decisions or not self._task_ok(message.task_id):
                raise EpisodeRefused(
                    "malformed",
                    f"episode of task {message.task_id[:100]!r} with {len(message.decisions)} decisions "
                    f"(this trainer: task {self.task_id!r}, at most {self.max_decisions})",
                )
            with self._lock:  # cheapest check first: a retried submission is the common refusal
                last = self.last_sequence.get(message.worker_id, -1)
            if message.worker_id and message.sequence <= last:
                raise EpisodeRefused("duplicate", f"{message.worker_id} #{message.sequence} (last accepted #{last})")
            if any(d.generation != generation for d in message.decisions):
                raise EpisodeRefused("generation", f"decided under generation {message.decisions[0].generation}")
            oldest = min((d.policy_version for d in message.decisions), default=version)
            if version - oldest > self.max_lag:
                raise EpisodeRefused("stale", f"version {oldest} is {version - oldest} behind {version}")
            episode = decode_episode(
                message, self.obs_dim, self.privileged_dim, self.rewards, self.timeout, self.max_decisions
            )
            with self._lock:
                last = self.last_sequence.get(episode.worker_id, -1)
                if episode.sequence <= last:
                    raise EpisodeRefused(
                        "duplicate", f"{episode.worker_id} #{episode.sequence} (last consumed #{last})"
                    )
                self.last_sequence[episode.worker_id] = episode.sequence
                self._pending.append(episode)
            return episode
        except EpisodeRefused as exc:
            with self._lock:
                self.dropped[exc.reason] += 1
            raise

    def pending_decisions(self) -> int:
        with self._lock:
            return sum(len(e) for e in self._pending)

    def take(self, min_decisions: int) -> list[Episode] | None:
        """All pending episodes once they hold at least `min_decisions` decisions, else None."""
        with self._lock:
            if sum(len(e) for e in self._pending) < min_decisions:
                return None
            episodes, self._pending = self._pending, []
            for e in episodes:
                self.consumed[e.worker_id] = max(self.consumed.get(e.worker_id, -1), e.sequence)
            return episodes

    def drop_stale(self, version: int) -> int:
        """After an update: forget pending episodes now more than max_lag behind; returns how many."""
        with self._lock:
            keep = [e for e in self._pending if version - int(e.versions.min()) <= self.max_lag]
            n = len(self._pending) - len(keep)
            self._pending = keep
            self.dropped["stale"] += n
            return n

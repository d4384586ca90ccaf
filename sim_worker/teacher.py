"""A teacher's episodes as imitation data: what the deployable actor saw at each decision, and
what the teacher chose there.

The teacher (the oracle supervisor, which decides on privileged simulator facts) runs ordinary
supervised training episodes (`explore`, so each record carries the critic's vector and the
episode keeps it). Its decisions are in the episode's summary; the actor observation it never
looked at is rebuilt by replaying the saved steps through a supervision session exactly as the
supervisor fed them (`sim_worker.replay`: the same quality monitor, reference library and
history rows), so the student learns from the inputs it will have when deployed and nothing
else. The replay checks itself: at every decision the teacher made, the replayed q_local and
q_global equal the ones the live session reported.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from pathlib import Path
from typing import Literal

import numpy as np

from agentic_exec.contract import ExecutionMode, OracleFacts
from agentic_exec.method.oracle import OracleConfig, OraclePolicy
from agentic_exec.method.policies import AlwaysExecutePolicy, PolicyHolder
from agentic_exec.method.session import EpisodeInfo, ReferenceCache, SessionConfig, SupervisionSession
from sim_worker.replay import ReplayMismatch, records_sent, replay_steps
from sim_worker.rollout import in_plan_order
from sim_worker.run_dir import RunDir


@dataclass(frozen=True)
class TeacherEpisode:
    """One teacher episode, per decision: actor observations [T, D], critic vectors [T, P] and the
    teacher's modes [T]; `end_reason` is the episode's ("success", "budget" or "reset")."""

    episode_id: str
    obs: np.ndarray
    privileged: np.ndarray
    modes: np.ndarray
    end_reason: str
    success: bool
    executed: np.ndarray | None = None
    """The modes the live supervisor carried out [T] (what the episode's rewards follow); None:
    the same as `modes`."""


#: Where a replayed decision's label comes from (`replay`).
Labels = Literal["live", "oracle", "oracle-pending"]


class OracleLabeller:
    """The oracle's mode at each decision of an episode someone else supervised, in order.

    The oracle reacts to events (a miss, a drop, a misplacement) by comparing its counters with
    those it saw at its previous decision. Which memory it labels with:

    - `pending=False`: its own, as if it had decided (an event is labelled once, at the first
      decision after it, whatever the student then did);
    - `pending=True`: what was carried out: while the student goes on EXECUTEing, an event it
      did not recover from stays pending and is labelled again at the next decisions, until
      the student recovers or the event is `window` nominal steps old (out of the actor's
      history, where nothing the student sees could still tell it). The oracle's decision can
      fall at the step a grasp is judged missed, while the fingers are still closing and its
      inputs do not yet tell a miss from a grasp; the next decision's do.
    """

    def __init__(self, pending: bool, window: int, oracle: OracleConfig | None = None):
        self.policy = OraclePolicy(oracle)
        self.state = self.policy.new_state()
        self.pending = pending
        self.window = window
        self._since: int | None = None

    def label(self, facts: OracleFacts, executed: ExecutionMode, nominal_step: int) -> ExecutionMode:
        trial = replace(self.state)
        mode, _, _ = self.policy.act(None, False, None, trial, oracle=facts)
        if not self.pending or executed is not ExecutionMode.EXECUTE or mode is ExecutionMode.EXECUTE:
            self.state, self._since = trial, None
            return mode
        if self._since is None:
            self._since = nominal_step
        if nominal_step - self._since >= self.window:  # forgotten: only what holds now counts
            self.state.see(facts)
            self._since = None
            mode, _, _ = self.policy.act(None, False, None, replace(self.state), oracle=facts)
        return mode


def replay(
    row: dict,
    arrays,
    low_level_policy: str,
    config: SessionConfig,
    references: ReferenceCache,
    labels: Labels = "live",
    window: int | None = None,
    oracle: OracleConfig | None = None,
) -> TeacherEpisode | None:
    """Rebuild one episode's decisions (`row`: its episodes.jsonl line, `arrays`: its .npz). None
    when it has no decision. Raises ReplayMismatch when the replay disagrees with the live session.

    labels "live": the modes the live supervisor chose (the teacher ran the episode); "oracle" or
    "oracle-pending": the modes the oracle would have chosen at each of these decisions, from the
    simulator facts the episode saved (`oracle_facts`), whoever ran it (`OracleLabeller`; an event
    stays pending for `window` nominal steps, None: the actor's history; `oracle`: the labelling
    oracle's constants, e.g. `after_push` for a teacher that was `oracle-push`)."""
    if "critic" not in arrays:
        raise ValueError(f"episode {row['episode_id']} has no critic vectors: record the teacher with explore")
    if labels != "live" and "oracle_facts" not in arrays:
        raise ValueError(f"episode {row['episode_id']} saved no oracle facts: it was recorded without explore")
    labeller = (
        OracleLabeller(pending=labels == "oracle-pending", window=window or config.history_length, oracle=oracle)
        if labels != "live"
        else None
    )
    info = EpisodeInfo(row["episode_id"], row["task_id"], low_level_policy)
    library = references.get(low_level_policy, row["task_id"])
    session = SupervisionSession(info, config, PolicyHolder(AlwaysExecutePolicy()), library)
    critic = arrays["critic"]
    sent = records_sent(row)
    if critic.shape[0] != sent:
        raise ReplayMismatch(f"episode {row['episode_id']}: {critic.shape[0]} critic vectors for {sent} records")
    obs, privileged, modes, executed = [], [], [], []
    for step in replay_steps(row, arrays, session, critic):
        decision = step.decision
        if decision is None:
            continue
        mode = ExecutionMode[step.live["mode"]] if step.live is not None else ExecutionMode.EXECUTE
        executed.append(int(mode))
        if labeller is not None:
            facts = OracleFacts.from_row(arrays["oracle_facts"][step.t])
            mode = labeller.label(facts, mode, decision.nominal_step)
        obs.append(decision.actor_obs)
        privileged.append(critic[step.t])
        modes.append(int(mode))
    if not modes:
        return None
    return TeacherEpisode(
        episode_id=row["episode_id"],
        obs=np.stack(obs).astype(np.float32),
        privileged=np.stack(privileged).astype(np.float32),
        modes=np.asarray(modes, dtype=np.int64),
        end_reason=row["end_reason"],
        success=bool(row["success"]),
        executed=np.asarray(executed, dtype=np.int64),
    )


def teacher_episodes(
    run_dir: Path,
    low_level_policy: str,
    references_dir: Path | None,
    config: SessionConfig | None = None,
    labels: Labels = "live",
    window: int | None = None,
    oracle: OracleConfig | None = None,
) -> list[TeacherEpisode]:
    """Every episode a rollout saved under `run_dir` (episodes.jsonl + episodes/*.npz), labelled
    as `replay` says."""
    config = config or SessionConfig(references_dir=references_dir)
    run = RunDir(run_dir)
    references = ReferenceCache(references_dir, config.quality)
    episodes = []
    for row in in_plan_order(run_dir, run.read_episodes()):
        with np.load(run.episode_file(row)) as arrays:
            episode = replay(row, arrays, low_level_policy, config, references, labels, window, oracle)
        if episode is not None:
            episodes.append(episode)
    return episodes

"""The q_local / q_global series of an evaluation's episodes and every decision of its
supervisors, recomputed from the stored episodes without simulating.

Episode files keep each control step's proprio and executed action but not the scores, and the
decision rows only the non-EXECUTE decisions. Both are rebuilt by replaying the stored steps
through a supervision session (`sim_worker.replay`, the one replay `sim_worker.teacher` uses too)
with the evaluation's reference libraries and the supervisor's default session settings: the
same quality monitor the live supervisor ran, checked against the q scores of every recorded
decision. The analyses (`experiments.analyses`) read only what this module returns.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from experiments.grid import EvalConfig, cell_dir, cell_episodes, cells, supervisor_name

#: A group of the analyses: (frozen policy, setting, supervisor name).
Group = tuple[str, str, str]


@dataclass(frozen=True)
class EpisodeScores:
    """One episode as the analyses see it. `t`, `q_local` and `q_global` have one entry per
    nominal step (the step's control step index and the scores after it); `decisions` one row
    per decision, EXECUTE included: nominal_step (1-based count of nominal steps, so its scores
    are entry nominal_step - 1), step, mode, q_local, q_global."""

    episode_id: str
    success: bool
    steps: int
    t: np.ndarray
    q_local: np.ndarray
    q_global: np.ndarray
    decisions: list[dict] = field(default_factory=list)
    recoveries: int = 0
    """RETRY and REPAIR decisions carried out."""
    recovery_steps: int = 0
    """Control steps the rollbacks took."""


def low_level_policy(directory: Path, default: str) -> str:
    """The frozen policy's name as the supervisor knew it (it picks the reference library): the
    backend its rollout's summary reports, else `default`."""
    summary = directory / "summary.json"
    if summary.is_file():
        policy = json.loads(summary.read_text()).get("policy") or {}
        return policy.get("name") or policy.get("backend") or default
    return default


def replay_episode(row: dict, arrays, session) -> EpisodeScores:
    """`row`'s scores and decisions, from its stored arrays fed to a fresh `session`."""
    from sim_worker.replay import replay_steps

    t, q_local, q_global, decisions = [], [], [], []
    for step in replay_steps(row, arrays, session):
        if step.recovery:
            continue
        t.append(step.t)
        q_local.append(step.q_local)
        q_global.append(step.q_global)
        d = step.decision
        if d is not None:
            mode = step.live["mode"] if step.live is not None else "EXECUTE"
            decisions.append(
                {
                    "nominal_step": d.nominal_step,
                    "step": d.step,
                    "mode": mode,
                    "q_local": d.q_local,
                    "q_global": d.q_global,
                }
            )
    return EpisodeScores(
        episode_id=row["episode_id"],
        success=bool(row["success"]),
        steps=int(row["steps"]),
        t=np.asarray(t, dtype=np.int64),
        q_local=np.asarray(q_local),
        q_global=np.asarray(q_global),
        decisions=decisions,
        recoveries=sum(d["mode"] in ("RETRY", "REPAIR") for d in row["decisions"]),
        recovery_steps=int(row.get("recovery_steps", 0)),
    )


def replay_run(cfg: EvalConfig) -> tuple[dict[Group, list[EpisodeScores]], int]:
    """Group -> its finished, planned episodes' scores (in plan order), and how many episodes had
    no episode file (left out)."""
    from agentic_exec.method.policies import AlwaysExecutePolicy, PolicyHolder
    from agentic_exec.method.session import EpisodeInfo, ReferenceCache, SessionConfig, SupervisionSession
    from sim_worker.run_dir import RunDir

    config = SessionConfig(references_dir=cfg.references_dir)
    references = ReferenceCache(cfg.references_dir, config.quality)
    out: dict[Group, list[EpisodeScores]] = {}
    missing = 0
    for cell in cells(cfg):
        frozen, setting, supervisor, suite = cell
        directory = cell_dir(cfg.run_dir, frozen.name, setting, supervisor, suite)
        policy = low_level_policy(directory, frozen.backend)
        scores = out.setdefault((frozen.name, setting, supervisor_name(supervisor)), [])
        for row in cell_episodes(cfg, cell):
            path = RunDir(directory).episode_file(row)
            if not path.is_file():
                missing += 1
                continue
            info = EpisodeInfo(row["episode_id"], row["task_id"], policy)
            session = SupervisionSession(
                info, config, PolicyHolder(AlwaysExecutePolicy()), references.get(policy, row["task_id"])
            )
            with np.load(path) as arrays:
                scores.append(replay_episode(row, arrays, session))
    return out, missing

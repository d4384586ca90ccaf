"""`train --warm-start oracle`: before PPO, the oracle supervises a few training episodes, the
actor imitates its decisions from the deployable inputs and the critic learns the returns they
earned (agentic_exec/method/imitation.py); the result is the trainer's first checkpoint, which
PPO then improves. The teacher's decisions count toward the training budget.
"""

from __future__ import annotations

import json
import logging
from pathlib import Path

import numpy as np
import torch

log = logging.getLogger(__name__)


def warm_start(
    rollout_cfg,
    checkpoint_dir: Path,
    *,
    low_level_policy: str,
    trainer_settings,
    imitation=None,
    progress: bool = True,
) -> dict:
    """Run the teacher's episodes (`rollout_cfg`: supervisor "oracle", explore, saved episodes),
    replay them into imitation data, fit a fresh actor-critic and write it as checkpoint v000000
    in `checkpoint_dir` (the trainer resumes from it). Returns what happened (JSON-able)."""
    from agentic_exec.contract import ExecutionMode
    from agentic_exec.method.imitation import ImitationConfig, episode_returns, imitate
    from agentic_exec.method.network import ActorCritic, CheckpointMeta
    from agentic_exec.method.rewards import episode_outcome
    from services.supervisor.settings import SupervisorSettings
    from sim_worker.rollout import run_rollout
    from sim_worker.teacher import teacher_episodes
    from trainer import checkpoint

    imitation = imitation or ImitationConfig()
    run_rollout(rollout_cfg, progress=progress)
    session = SupervisorSettings(references_dir=rollout_cfg.references_dir, rest_port=None).session_config()
    episodes = teacher_episodes(rollout_cfg.run_dir, low_level_policy, rollout_cfg.references_dir, session)
    if not episodes:
        raise RuntimeError(f"the teacher's rollout in {rollout_cfg.run_dir} left no decisions to imitate")
    rewards, ppo = trainer_settings.reward_config(), trainer_settings.ppo_config()
    obs, modes, privileged, returns = episode_returns(
        episodes,
        lambda e: episode_outcome(e.end_reason, e.success, int(e.modes[-1]), trainer_settings.timeout),
        rewards,
        ppo.gamma,
    )
    network = ActorCritic(trainer_settings.network_config(), seed=trainer_settings.seed)
    metrics = imitate(
        network,
        obs,
        privileged if network.config.privileged_dim else None,
        modes,
        returns,
        imitation,
        torch.Generator().manual_seed(trainer_settings.seed),
    )
    state = checkpoint.TrainerState(generation=1, decisions=int(len(modes)), episodes=len(episodes))
    meta = CheckpointMeta(
        network=network.config,
        policy_version=0,
        generation=1,
        decision_interval=trainer_settings.decision_interval,
        history_length=trainer_settings.history_length,
        notes={"task_id": trainer_settings.task_id, "warm_start": "oracle", "decisions": int(len(modes))},
    )
    path = checkpoint.save(
        checkpoint_dir,
        network,
        meta,
        ppo.optimizer(network),
        state,
        torch.Generator().manual_seed(trainer_settings.seed),
    )
    summary = {
        "teacher_episodes": len(episodes),
        "teacher_successes": int(sum(e.success for e in episodes)),
        "decisions": int(len(modes)),
        "teacher_modes": {mode.name: int(np.sum(modes == mode)) for mode in ExecutionMode},
        "metrics": metrics,
        "checkpoint": str(path),
    }
    (checkpoint_dir.parent / "warm_start.json").write_text(json.dumps(summary, indent=2))
    log.info("warm start: %d teacher decisions imitated, accuracy %.3f", len(modes), metrics["imitation/accuracy"])
    return summary

"""`train --warm-start oracle`: before PPO, the oracle supervises a few training episodes, the
actor imitates its decisions from the deployable inputs and the critic learns the returns they
earned (agentic_exec/method/imitation.py); the result is the trainer's first checkpoint, which
PPO then improves. The teacher's decisions count toward the training budget.

With `rounds` > 1 the warm start is DAgger (Ross et al., 2011): each later round lets the newest
student supervise as many training episodes (modes sampled), the oracle labels every decision the
student met from the simulator facts those episodes saved, and a fresh student is fitted to all
rounds' decisions. The student thus learns what to do in the states its own mistakes lead to,
which the teacher's episodes never show.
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
    rounds: int = 1,
    labels: str = "oracle",
    window: int | None = None,
    round_eval=None,
    progress: bool = True,
) -> dict:
    """Run the teacher's episodes (`rollout_cfg`: supervisor "oracle", explore, saved episodes),
    replay them into imitation data, fit a fresh actor-critic, then `rounds` - 1 DAgger rounds
    (module docstring), the student's decisions labelled as `labels` says ("oracle" or
    "oracle-pending", `sim_worker.teacher.OracleLabeller`, pending for `window` nominal steps, None: the
    actor's history); write the last student as checkpoint
    v000000 in `checkpoint_dir` (the trainer resumes from it). With `round_eval` (a rollout config
    without supervisor) every round's student is also evaluated greedily on its episodes, one
    metrics.jsonl row each (phase "dagger-eval"). Returns what happened (JSON-able)."""
    from agentic_exec.contract import ORACLE_PUSH, ExecutionMode
    from agentic_exec.method.imitation import ImitationConfig, episode_returns, executed_modes, imitate
    from agentic_exec.method.network import ActorCritic, CheckpointMeta
    from agentic_exec.method.oracle import OracleConfig
    from agentic_exec.method.policies import LearnedPolicy
    from agentic_exec.method.rewards import episode_outcome, episode_rewards
    from services.supervisor.settings import SupervisorSettings
    from sim_worker.rollout import run_rollout
    from sim_worker.teacher import teacher_episodes
    from trainer import checkpoint

    if rounds < 1:
        raise ValueError(f"rounds={rounds} must be >= 1")
    imitation = imitation or ImitationConfig()
    session = SupervisorSettings(
        references_dir=rollout_cfg.references_dir, rest_port=None, recovery=rollout_cfg.recovery
    ).session_config()
    # the later rounds' labels come from the same oracle as the teacher's episodes
    oracle = OracleConfig(after_push=rollout_cfg.supervisor == ORACLE_PUSH)
    rewards, ppo = trainer_settings.reward_config(), trainer_settings.ppo_config()
    base_dir = Path(rollout_cfg.run_dir)

    def outcome_of(e):
        return episode_outcome(e.end_reason, e.success, int(executed_modes(e)[-1]), trainer_settings.timeout)

    episodes, history = [], []
    network = meta = metrics = None
    trained_on = 0
    for r in range(rounds):
        cfg = rollout_cfg
        if r > 0:  # the newest student supervises; the oracle labels afterwards
            cfg = rollout_cfg.model_copy(
                update={
                    "supervisor": str(base_dir / f"student_round{r - 1:02d}.safetensors"),
                    "seed": rollout_cfg.seed + 1000 * r,
                    "run_dir": base_dir / f"round{r:02d}",
                }
            )
        run_rollout(cfg, progress=progress)
        new = teacher_episodes(
            cfg.run_dir, low_level_policy, cfg.references_dir, session, "live" if r == 0 else labels, window, oracle
        )
        if not new and r == 0:
            raise RuntimeError(f"the teacher's rollout in {cfg.run_dir} left no decisions to imitate")
        episodes += new
        obs, modes, privileged, returns = episode_returns(episodes, outcome_of, rewards, ppo.gamma)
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
        meta = CheckpointMeta(
            network=network.config,
            policy_version=0,
            generation=1,
            decision_interval=trainer_settings.decision_interval,
            history_length=trainer_settings.history_length,
            notes={
                "task_id": trainer_settings.task_id,
                "warm_start": "oracle",
                "rounds": r + 1,
                "decisions": len(modes),
            },
        )
        student = base_dir / f"student_round{r:02d}.safetensors"
        LearnedPolicy(network, meta).save_checkpoint(student)
        evaluated = None
        if round_eval is not None:
            evaluated = _evaluate_student(round_eval, student, base_dir / f"eval_round{r:02d}", progress)
            _log_round_evaluation(checkpoint_dir, r, len(modes), evaluated)
        new_modes = np.concatenate([e.modes for e in new]) if new else np.zeros(0, dtype=np.int64)
        new_executed = np.concatenate([executed_modes(e) for e in new]) if new else np.zeros(0, dtype=np.int64)
        history.append(
            {
                "round": r,
                "supervisor": "oracle" if r == 0 else "student",
                "episodes": len(new),
                "successes": int(sum(e.success for e in new)),
                "decisions": int(len(new_modes)),
                "labels": {m.name: int(np.sum(new_modes == m)) for m in ExecutionMode},
                "executed": {m.name: int(np.sum(new_executed == m)) for m in ExecutionMode},
                "agreement": float(np.mean(new_modes == new_executed)) if len(new_modes) else None,
                "accuracy": metrics["imitation/accuracy"],
                "evaluated": evaluated,
            }
        )
        if r > 0:
            returns_of_new = [
                float(episode_rewards(executed_modes(e), outcome_of(e), rewards).rewards.sum()) for e in new
            ]
            _log_student_round(checkpoint_dir, r, trained_on, new, returns_of_new)
        trained_on = int(len(modes))
        log.info(
            "warm start round %d: %d episodes (%d successes), %d decisions, training accuracy %.3f",
            r,
            len(new),
            history[-1]["successes"],
            len(new_modes),
            metrics["imitation/accuracy"],
        )
    state = checkpoint.TrainerState(generation=1, decisions=int(len(modes)), episodes=len(episodes))
    path = checkpoint.save(
        checkpoint_dir,
        network,
        meta,
        ppo.optimizer(network),
        state,
        torch.Generator().manual_seed(trainer_settings.seed),
    )
    summary = {
        "teacher_episodes": history[0]["episodes"],
        "teacher_successes": history[0]["successes"],
        "episodes": len(episodes),
        "decisions": int(len(modes)),
        "teacher_modes": {mode.name: int(np.sum(modes == mode)) for mode in ExecutionMode},
        "rounds": history,
        "metrics": metrics,
        "checkpoint": str(path),
    }
    (checkpoint_dir.parent / "warm_start.json").write_text(json.dumps(summary, indent=2))
    log.info("warm start: %d decisions imitated, accuracy %.3f", len(modes), metrics["imitation/accuracy"])
    return summary


def _log_student_round(checkpoint_dir: Path, r: int, trained_on: int, episodes, returns: list[float]) -> None:
    """One metrics.jsonl row for a DAgger round: how the student fitted on `trained_on` decisions
    did in the training episodes it supervised (modes sampled), at x = those decisions; the
    training curve and `experiments.learning_curves` read it like a PPO update's row."""
    from agentic_exec.contract import ExecutionMode
    from agentic_exec.method.imitation import executed_modes
    from trainer.learner import METRICS_FILE

    executed = np.concatenate([executed_modes(e) for e in episodes]) if episodes else np.zeros(0, dtype=np.int64)
    row = {
        "decisions": trained_on,
        "generation": 1,
        "phase": "dagger",
        "round": r,
        "charts/success_rate": float(np.mean([e.success for e in episodes])) if episodes else float("nan"),
        "charts/episodes": len(episodes),
        "charts/episode_return": float(np.mean(returns)) if returns else float("nan"),
    }
    for mode in ExecutionMode:
        row[f"charts/decisions_{mode.name.lower()}"] = float(np.mean(executed == mode)) if len(executed) else 0.0
    checkpoint_dir.mkdir(parents=True, exist_ok=True)
    with (checkpoint_dir / METRICS_FILE).open("a") as f:
        f.write(json.dumps(row) + "\n")


def _evaluate_student(template, student: Path, run_dir: Path, progress: bool) -> dict:
    """Success of `student`, greedy, on the episodes of `template` (a RolloutConfig)."""
    from sim_worker.rollout import run_rollout
    from sim_worker.run_dir import RunDir

    cfg = template.model_copy(update={"supervisor": str(student), "run_dir": run_dir, "explore": False})
    run_rollout(cfg, progress=progress)
    rows = RunDir(run_dir).read_episodes()
    return {"episodes": len(rows), "successes": int(sum(bool(r["success"]) for r in rows))}


def _log_round_evaluation(checkpoint_dir: Path, r: int, trained_on: int, evaluated: dict) -> None:
    """One metrics.jsonl row for a round's greedy evaluation, at x = the decisions its student
    was fitted on; the training curve draws it beside the training episodes' success."""
    from trainer.learner import METRICS_FILE

    row = {
        "decisions": trained_on,
        "generation": 1,
        "phase": "dagger-eval",
        "round": r,
        "eval/success_rate": evaluated["successes"] / max(evaluated["episodes"], 1),
        "eval/episodes": evaluated["episodes"],
    }
    checkpoint_dir.mkdir(parents=True, exist_ok=True)
    with (checkpoint_dir / METRICS_FILE).open("a") as f:
        f.write(json.dumps(row) + "\n")

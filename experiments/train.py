"""`agentic-exec train`: the main job. Learn an agentic policy for one LIBERO task and compare it,
on the same episodes, with always-execute and the threshold rule.

1. Reference libraries for q_global: collected (successful episodes of the frozen policy) when the
   task has none.
2. A trainer process (`agentic-exec trainer`, so it can die and be restarted like in a deployment)
   on <run>/checkpoints, a supervisor that sends it training episodes and swaps in every new
   policy version, an action server, and simulation workers that run training episodes (modes
   sampled) until the trainer has consumed `decisions` decisions.
3. Paired evaluation of the newest checkpoint, always-execute and the threshold rule in the
   standard and the disturbance setting: the same initial states, disturbance seeds and frozen
   policy seeds for all three; a table with 95% intervals, success.png and training_curve.png.
"""

from __future__ import annotations

import contextlib
import json
import logging
import math
import time
from pathlib import Path
from typing import Any, Literal

from pydantic import Field

from agentic_exec.config import Config
from agentic_exec.contract import ALWAYS_EXECUTE, HIDDEN_SIZES, ORACLE, THRESHOLD
from agentic_exec.logs import NOTICE
from agentic_exec.method.rewards import TimeoutRule

log = logging.getLogger(__name__)

SETTINGS = ("standard", "disturbance")
BASELINES = (ALWAYS_EXECUTE, THRESHOLD)


class TrainConfig(Config):
    """One training run; every field is a `train` option of the same name."""

    suite: Literal["libero_spatial", "libero_object", "libero_goal", "libero_10"] = "libero_spatial"
    """LIBERO suite."""
    task: int = Field(default=0, ge=0, le=9)
    """Task index within the suite (one agentic policy per task)."""
    decisions: int = Field(default=3000, ge=0)
    """Training budget: decisions consumed by the warm start and PPO updates together (the paper
    trains up to 1,000,000); PPO runs only while the warm start has left some of it, so 0 keeps
    the warm start's student as it is."""
    train_setting: Literal["standard", "disturbance", "mix"] = "mix"
    """Setting of the training episodes; mix disturbs half of them (drawn per episode), so the policy
    learns both when to recover and when to leave a healthy episode alone."""
    eval_episodes: int = Field(default=10, ge=1)
    """Evaluation episodes per setting and policy (initial states 0, 1, ...)."""
    eval_settings: list[Literal["standard", "disturbance"]] = Field(
        default_factory=lambda: list(SETTINGS), min_length=1
    )
    """Settings the learned policy is evaluated in, each against the baselines on the same episodes."""
    workers: int = Field(default=2, ge=0)
    """Simulation worker processes (0: every episode in this process, for debugging and tests)."""
    backend: str = "scripted"
    """Frozen low-level policy (an action-server backend)."""
    backend_options: dict[str, Any] = Field(default_factory=dict)
    """Its options, e.g. {"noise": 0.02}."""
    references: Path = Path("references")
    """Directory of reference libraries; missing ones are collected."""
    reference_successes: int = Field(default=50, ge=2)
    """Successful episodes per collected library (the paper's N)."""
    batch_decisions: int = Field(default=512, ge=8)
    """Decisions per PPO update (docs/training.md)."""
    ppo: dict[str, Any] = Field(default_factory=dict)
    """Further PPOConfig overrides for the trainer, e.g. {"learning_rate": 3e-4} (docs/training.md)."""
    timeout: TimeoutRule = "bootstrap"
    """How the trainer counts a training episode whose step budget ran out: truncation bootstrapped
    from the critic's value of its last state, or a terminal failure as evaluation counts it."""
    baselines: list[Literal["always-execute", "threshold", "oracle"]] = Field(default_factory=lambda: list(BASELINES))
    """Supervisors evaluated beside the learned policy on the same episodes; always-execute, the
    paired baseline, is always among them (oracle: the diagnostic bound, docs/oracle.md)."""
    warm_start: Literal["none", "oracle"] = "none"
    """oracle: before PPO, the oracle supervises `warm_start_episodes` training episodes and the actor
    imitates its decisions from its own inputs (docs/training.md, Warm start); their decisions count
    toward `decisions`."""
    warm_start_episodes: int = Field(default=40, ge=1)
    """Teacher episodes of the warm start (and of each later round)."""
    warm_start_rounds: int = Field(default=1, ge=1)
    """Rounds of the warm start: 1 imitates the oracle's own episodes; each further round (DAgger)
    lets the newest student supervise `warm_start_episodes` episodes, which the oracle labels."""
    dagger_labels: Literal["oracle", "oracle-pending"] = "oracle"
    """How the oracle labels a student's decisions in the DAgger rounds: an event at the first
    decision after it, or again at every later decision until the student recovers or it leaves
    the actor's history (sim_worker.teacher.OracleLabeller)."""
    dagger_window: int | None = Field(default=None, ge=1)
    """With --dagger-labels oracle-pending: nominal steps an event the student did not recover from
    stays labelled (10: the decision after it too); None: the actor's history length."""
    round_eval_episodes: int = Field(default=0, ge=0)
    """With --warm-start oracle: evaluate every round's student greedily on this many episodes of the
    first --eval-settings setting (the first episodes of the final evaluation), for a learning
    curve of the greedy students (metrics.jsonl eval/success_rate, training_curve.png); 0: none."""
    imitation: dict[str, Any] = Field(default_factory=dict)
    """ImitationConfig overrides for the warm start, e.g. {"class_weight_power": 0.0} (docs/training.md)."""
    hidden: tuple[int, ...] = HIDDEN_SIZES
    """Hidden sizes of actor and critic."""
    seed: int = 0
    """Seed of evaluation episodes (and of training, unless `train_seed` is given)."""
    train_seed: int | None = None
    """Seed of training: its episodes (train_seed + 1, the warm start's + 3), the network's
    initialisation and the trainer's sampling; None: `seed`. Vary it alone to repeat a training
    over seeds that are all evaluated on the same episodes."""
    run_dir: Path | None = None
    """Output directory (default runs/<time>-train-<suite>)."""
    max_steps: int | None = Field(default=None, ge=1)
    """Step budget override (smoke tests); None: the suite's."""
    trainer: str | None = None
    """HOST:PORT of a running trainer to join (its own checkpoints and settings); None starts one."""
    policy_server: str | None = None
    """HOST:PORT (or openpi://, openvla://, lerobot://) of a running frozen policy; None starts an action server."""

    def check(self) -> list[str]:
        from agentic_exec.method.imitation import ImitationConfig

        problems = []
        if self.decisions == 0 and self.warm_start == "none":
            problems.append("decisions=0 trains nothing: give a budget, or a --warm-start whose student is kept")
        if self.round_eval_episodes and self.warm_start == "none":
            problems.append("round_eval_episodes evaluates the warm start's students: give --warm-start oracle")
        if self.dagger_window is not None and self.dagger_labels != "oracle-pending":
            problems.append("dagger_window applies to --dagger-labels oracle-pending only")
        try:  # before minutes of reference collection, not after
            ImitationConfig(**self.imitation)
        except ValueError as error:
            problems.append(f"imitation: {error}")
        return problems


def run_train(cfg: TrainConfig, progress: bool = True) -> dict:
    from tqdm import tqdm

    import sim_worker.env  # noqa: F401 - quiets robosuite's import-time warnings before anything loads LIBERO
    from agentic_exec.method.references import library_filename
    from experiments.evaluation import compare, modes_by_outcome, plot_comparison, plot_training_curve
    from sim_worker.collect import CollectConfig, collect_references
    from sim_worker.disturbance import DisturbanceConfig
    from sim_worker.rollout import RolloutConfig, run_rollout
    from sim_worker.run_dir import RunDir, default_run_dir
    from trainer.learner import METRICS_FILE

    t_start = time.perf_counter()
    run = RunDir(cfg.run_dir or default_run_dir("train", cfg.suite)).create()
    run.write_json(run.config, cfg.model_dump(mode="json"))
    timings: dict[str, float] = {}
    common = dict(
        policy_server=cfg.policy_server,
        suite=cfg.suite,
        tasks=[cfg.task],
        workers=cfg.workers,
        backend=cfg.backend,
        backend_options=cfg.backend_options,
        max_steps=cfg.max_steps,
    )

    from sim_worker.env import critic_dim

    privileged_dim = critic_dim(cfg.suite, cfg.task)
    if cfg.trainer is not None:  # fail before minutes of reference collection
        _check_trainer(cfg, privileged_dim)

    # 1. reference libraries
    t0 = time.perf_counter()
    from services.action_server.backend import create_backend

    backend_name = create_backend(cfg.backend, **cfg.backend_options).metadata().backend
    if not (cfg.references / library_filename(backend_name, cfg.suite, cfg.task)).is_file():
        what = f"{backend_name} / {cfg.suite} task {cfg.task}"
        log.info("no reference library for %s: collecting one", what, extra=NOTICE)
        rollout = RolloutConfig(**common, run_dir=run.path / "references", seed=cfg.seed + 2, save_episodes=True)
        (row,) = collect_references(
            CollectConfig(rollout=rollout, successes=cfg.reference_successes, out_dir=cfg.references), progress=progress
        )
        if not row["library"]:
            raise RuntimeError(f"only {row['successes']} of {row['attempted']} reference episodes succeeded")
    timings["references_s"] = time.perf_counter() - t0

    # 2. training
    t0 = time.perf_counter()
    train_disturbance = {
        "standard": DisturbanceConfig(),
        "disturbance": DisturbanceConfig(enabled=True),
        "mix": DisturbanceConfig(enabled=True, probability=0.5),
    }[cfg.train_setting]
    warm = None
    if cfg.warm_start == "oracle":
        if cfg.trainer is not None:
            raise ValueError("--warm-start starts the trainer's first checkpoint; it cannot join a running --trainer")
        from agentic_exec.method.imitation import ImitationConfig
        from experiments.warm_start import warm_start

        teacher_cfg = RolloutConfig(
            **common,
            episodes=cfg.warm_start_episodes,
            seed=_train_seed(cfg) + 3,
            explore=True,
            supervisor=ORACLE,
            references_dir=cfg.references,
            disturbance=train_disturbance,
            run_dir=run.path / "warm_start",
            save_episodes=True,
        )
        warm = warm_start(
            teacher_cfg,
            run.path / "checkpoints",
            low_level_policy=backend_name,
            trainer_settings=_trainer_settings(cfg, privileged_dim),
            imitation=ImitationConfig(**cfg.imitation),
            rounds=cfg.warm_start_rounds,
            labels=cfg.dagger_labels,
            window=cfg.dagger_window,
            round_eval=RolloutConfig(
                **common,
                episodes=cfg.round_eval_episodes,
                seed=cfg.seed,
                references_dir=cfg.references,
                disturbance=DisturbanceConfig(enabled=cfg.eval_settings[0] == "disturbance"),
                run_dir=run.path / "warm_start",
            )
            if cfg.round_eval_episodes
            else None,
            progress=progress,
        )
    with _trainer(cfg, run, privileged_dim) as trainer:
        from trainer.client import TrainerClient

        client = TrainerClient(trainer)
        # a joined trainer may have trained before; the warm start's decisions count
        start = client.status().decisions - (warm["decisions"] if warm else 0)
        spent = warm is not None and warm["decisions"] >= cfg.decisions
        if spent:
            log.info(
                "the warm start's %d decisions spend the budget of %d: no PPO update, its student is the policy",
                warm["decisions"],
                cfg.decisions,
                extra=NOTICE,
            )
        bar = tqdm(
            total=cfg.decisions, desc="training", unit="decision", disable=not progress or spent, dynamic_ncols=True
        )

        def budget_reached() -> bool:
            status = client.status()
            bar.n = min(status.decisions - start, cfg.decisions)
            bar.set_postfix(version=status.policy_version, pending=status.pending_decisions)
            bar.refresh()
            return status.decisions - start >= cfg.decisions

        # Enough episodes for the budget at ~20 decisions an episode; the run stops when it is spent.
        episodes = max(cfg.workers, 1, math.ceil(cfg.decisions / 10))
        train_cfg = RolloutConfig(
            **common,
            episodes=episodes,
            seed=_train_seed(cfg) + 1,
            explore=True,
            supervisor=ALWAYS_EXECUTE,
            trainer=trainer,
            references_dir=cfg.references,
            disturbance=train_disturbance,
            run_dir=run.path / "training" / "round00",
            save_episodes=False,
        )
        while not budget_reached():
            run_rollout(train_cfg, progress=False, until=budget_reached)
            train_cfg = _next_round(train_cfg, episodes)
        bar.close()
        status = client.status()
        # the trainer's newest version, as every supervisor receives it: the same file whether it
        # was started here or joined
        learned = str(client.save_current_policy(run.path / "policy.safetensors"))
        client.close()
    timings["training_s"] = time.perf_counter() - t0

    # 3. paired evaluation
    t0 = time.perf_counter()
    results: dict[str, dict[str, list[dict]]] = {}
    for setting in dict.fromkeys(cfg.eval_settings):
        disturbance = DisturbanceConfig(enabled=setting == "disturbance")
        results[setting] = {}
        baselines = dict.fromkeys([ALWAYS_EXECUTE, *cfg.baselines])
        for policy_name, policy in (("learned", learned), *((b, b) for b in baselines)):
            out = run.sub(f"eval/{setting}/{policy_name}")
            eval_cfg = RolloutConfig(
                **common,
                episodes=cfg.eval_episodes,
                seed=cfg.seed,
                supervisor=policy,
                references_dir=cfg.references,
                disturbance=disturbance,
                run_dir=out.path,
            )
            run_rollout(eval_cfg, progress=progress)
            results[setting][policy_name] = out.read_episodes()
    timings["evaluation_s"] = time.perf_counter() - t0
    rows = compare(results)
    by_outcome = modes_by_outcome(results)
    title = f"{cfg.suite} task {cfg.task}, {status.decisions} training decisions"
    plot_comparison(rows, run.success_plot, title)
    train_setting = "standard" if cfg.train_setting == "standard" else "disturbance"
    references = {
        f"{r['policy']}, evaluated ({r['setting']})": r["rate"]
        for r in rows
        if r["policy"] == ALWAYS_EXECUTE and r["setting"] == train_setting
    }
    plot_training_curve(run.path / "checkpoints" / METRICS_FILE, run.path / "training_curve.png", title, references)
    timings["wall_s"] = time.perf_counter() - t_start
    summary = {
        "suite": cfg.suite,
        "task": cfg.task,
        "decisions": status.decisions,
        "training_episodes": status.episodes,
        "policy_version": status.policy_version,
        "dropped": dict(status.dropped),
        "warm_start": warm,
        "checkpoint": learned,
        "rows": rows,
        "modes_by_outcome": by_outcome,
        "timings": timings,
        "run_dir": str(run.path),
    }
    run.write_json(run.summary, summary)
    return summary


def _train_seed(cfg: TrainConfig) -> int:
    return cfg.seed if cfg.train_seed is None else cfg.train_seed


def _next_round(cfg, episodes: int):
    """The next training round: later initial states and seeds, its own directory."""
    index = int(cfg.run_dir.name.removeprefix("round")) + 1
    return cfg.replace(first_episode=cfg.first_episode + episodes, run_dir=cfg.run_dir.with_name(f"round{index:02d}"))


@contextlib.contextmanager
def _trainer(cfg: TrainConfig, run, privileged_dim: int):
    """The trainer's address: cfg.trainer (checked to fit this task's critic input) or a trainer
    process started here on <run>/checkpoints, stopped on exit."""
    from agentic_exec.processes import started_process

    if cfg.trainer is not None:
        _check_trainer(cfg, privileged_dim)
        yield cfg.trainer
        return
    args = [
        "trainer",
        "--port",
        "0",
        "--checkpoint-dir",
        str(run.path / "checkpoints"),
        "--log-dir",
        str(run.path / "tensorboard"),
        "--privileged-dim",
        str(privileged_dim),
        "--ppo",
        json.dumps({**cfg.ppo, "batch_decisions": cfg.batch_decisions}),
        "--timeout",
        cfg.timeout,
        "--hidden",
        json.dumps(list(cfg.hidden)),
        "--task-id",
        f"{cfg.suite}/{cfg.task}",
        "--seed",
        str(_train_seed(cfg)),
    ]
    with started_process(*args, log_file=run.path / "trainer.log") as (_, address):
        yield address


def _trainer_settings(cfg: TrainConfig, privileged_dim: int):
    """The settings the trainer process gets from `_trainer`'s arguments (for the warm start's
    network, which the trainer must accept as its own)."""
    from trainer.settings import TrainerSettings

    return TrainerSettings(
        privileged_dim=privileged_dim,
        ppo={**cfg.ppo, "batch_decisions": cfg.batch_decisions},
        hidden=cfg.hidden,
        timeout=cfg.timeout,
        task_id=f"{cfg.suite}/{cfg.task}",
        seed=_train_seed(cfg),
    )


def _check_trainer(cfg: TrainConfig, privileged_dim: int) -> None:
    """A joined trainer must train a critic of this task's input size; ValueError otherwise."""
    from trainer.client import TrainerClient

    with TrainerClient(cfg.trainer) as client:
        have = client.current_policy_meta().network.privileged_dim
    if have != privileged_dim:
        raise ValueError(
            f"trainer {cfg.trainer} has a critic input of {have}; {cfg.suite} task {cfg.task} needs {privileged_dim}"
        )

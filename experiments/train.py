"""`agentic-exec train`: the main job. Learn one agentic policy for one or several LIBERO tasks of
a suite and compare it, on the same episodes, with always-execute and the threshold rule, per task
and pooled.

1. Reference libraries for q_global: collected (successful episodes of the frozen policy) for every
   task that has none.
2. A trainer process (`agentic-exec trainer`, so it can die and be restarted like in a deployment)
   on <run>/checkpoints, a supervisor that sends it training episodes and swaps in every new
   policy version, an action server, and simulation workers that run training episodes (modes
   sampled) until the trainer has consumed `decisions` decisions; with several tasks the episodes
   are dealt round-robin over them in blocks of `task_block` (a uniform draw), one PPO learner.
3. Paired evaluation of the newest checkpoint, always-execute and the threshold rule in the
   standard and the disturbance setting: the same initial states, disturbance seeds and frozen
   policy seeds for all three; a table with 95% intervals, success.png and training_curve.png.

Run again on its --run-dir with the same settings, an interrupted run goes on where it stopped:
collected libraries, finished warm-start rounds, training and evaluation episodes are kept, and
the trainer resumes from its newest checkpoint (the decisions since it are trained again).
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

from agentic_exec.config import Config, setting_changes
from agentic_exec.contract import ALWAYS_EXECUTE, HIDDEN_SIZES, THRESHOLD
from agentic_exec.logs import NOTICE
from agentic_exec.method.rewards import TimeoutRule
from agentic_exec.suites import TaskSelectionError, format_task_range, parse_task_range

log = logging.getLogger(__name__)

SETTINGS = ("standard", "disturbance")
BASELINES = (ALWAYS_EXECUTE, THRESHOLD)


class TrainConfig(Config):
    """One training run; every field is a `train` option of the same name."""

    suite: Literal["libero_spatial", "libero_object", "libero_goal", "libero_10"] = "libero_spatial"
    """LIBERO suite."""
    tasks: str = "0"
    """Tasks of the suite the one agentic policy is trained on: "all", a range "0-4" or a list "0,3,7";
    training episodes are dealt round-robin over them (docs/training.md)."""
    task: int | None = Field(default=None, ge=0, le=9)
    """One task to train on: the same as --tasks N."""
    eval_tasks: str | None = None
    """Tasks evaluated ("all", "5-9", "0,3"), e.g. tasks it never trained on; None: the training tasks."""
    task_block: int = Field(default=5, ge=1)
    """With several training tasks: training episodes of one task in a row before the next task's turn
    (each block builds its task's env once, about a second)."""
    decisions: int = Field(default=3000, ge=0)
    """Training budget: decisions consumed by the warm start and PPO updates together (the paper
    trains up to 1,000,000); PPO runs only while the warm start has left some of it, so 0 keeps
    the warm start's student as it is."""
    train_setting: Literal["standard", "disturbance", "mix"] = "mix"
    """Setting of the training episodes; mix disturbs half of them (drawn per episode), so the policy
    learns both when to recover and when to leave a healthy episode alone."""
    eval_episodes: int = Field(default=10, ge=1)
    """Evaluation episodes per task, setting and policy (initial states 0, 1, ...)."""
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
    recovery: dict[str, Any] = Field(default_factory=dict)
    """RecoveryConfig fields for every supervisor of the run (teacher, training, evaluation), e.g.
    {"gripper": "as-before", "skip_pushed": true}: gripper "as-before" (as the policy had it at the
    target step; default "open", the paper's), skip_pushed (rollback targets from before a push),
    posture "joints" (return the joint posture too; default "pose"), retry_horizon, repair_horizon,
    repair_fallback (docs/method.md, Recovery)."""
    references: Path = Path("references")
    """Directory of reference libraries; missing ones are collected (a task whose frozen policy fails too often
    to fill one runs without, with a warning)."""
    reference_successes: int = Field(default=50, ge=2)
    """Successful episodes per collected library (the paper's N)."""
    batch_decisions: int = Field(default=512, ge=8)
    """Decisions per PPO update (docs/training.md)."""
    ppo: dict[str, Any] = Field(default_factory=dict)
    """Further PPOConfig overrides for the trainer, e.g. {"learning_rate": 3e-4} (docs/training.md)."""
    timeout: TimeoutRule = "bootstrap"
    """How the trainer counts a training episode whose step budget ran out: truncation bootstrapped
    from the critic's value of its last state, or a terminal failure as evaluation counts it."""
    baselines: list[Literal["always-execute", "threshold", "oracle", "oracle-push"]] = Field(
        default_factory=lambda: list(BASELINES)
    )
    """Supervisors evaluated beside the learned policy on the same episodes; always-execute, the
    paired baseline, is always among them (oracle: the diagnostic bound, docs/oracle.md)."""
    warm_start: Literal["none", "oracle", "oracle-push"] = "none"
    """oracle: before PPO, the oracle supervises `warm_start_episodes` training episodes and the actor
    imitates its decisions from its own inputs (docs/training.md, Warm start); their decisions count
    toward `decisions`. oracle-push: the same with the oracle that also rolls back right after each
    push (docs/oracle.md), the teacher for a frozen policy a push sends off its demonstrations."""
    warm_start_episodes: int = Field(default=40, ge=1)
    """Teacher episodes of the warm start (and of each later round), spread over the training tasks
    (ceil(N / tasks) per task)."""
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
    """With --warm-start oracle: evaluate every round's student greedily on this many episodes per
    evaluated task of the first --eval-settings setting (the first episodes of the final evaluation), for a learning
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
    """Output directory (default runs/<time>-train-<suite>); one that holds an interrupted run with the same
    settings resumes it."""
    max_steps: int | None = Field(default=None, ge=1)
    """Step budget override (smoke tests); None: the suite's."""
    trainer: str | None = None
    """HOST:PORT of a running trainer to join (its own checkpoints and settings); None starts one."""
    policy_server: str | None = None
    """HOST:PORT (or openpi://, openvla://, lerobot://) of a running frozen policy; None starts an action server."""

    def check(self) -> list[str]:
        from agentic_exec.method.imitation import ImitationConfig
        from sim_worker.rollout import recovery_problems

        problems = recovery_problems(self.recovery)
        if self.task is not None and "tasks" in self.model_fields_set and self.tasks != str(self.task):
            problems.append(f"task={self.task} and tasks={self.tasks!r} disagree: give one of --task, --tasks")
        for name, spec in (("tasks", self.tasks), ("eval_tasks", self.eval_tasks)):
            try:
                parse_task_range(spec) if spec is not None else None
            except TaskSelectionError as error:
                problems.append(f"{name}: {error}")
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

    @property
    def train_tasks(self) -> list[int]:
        """The task indices trained on (--task N is --tasks N)."""
        return parse_task_range(str(self.task) if self.task is not None else self.tasks)

    @property
    def evaluated_tasks(self) -> list[int]:
        """The task indices evaluated: --eval-tasks, else the training tasks."""
        return parse_task_range(self.eval_tasks) if self.eval_tasks is not None else self.train_tasks

    @property
    def task_id(self) -> str:
        """The trainer's task id, "<suite>/<tasks>" (it refuses episodes of other tasks)."""
        return f"{self.suite}/{format_task_range(self.train_tasks)}"


def run_train(cfg: TrainConfig, progress: bool = True) -> dict:
    from tqdm import tqdm

    import sim_worker.env  # noqa: F401 - quiets robosuite's import-time warnings before anything loads LIBERO
    from experiments.evaluation import (
        POOLED,
        compare_tasks,
        modes_by_outcome,
        plot_comparison,
        plot_training_curve,
        task_groups,
    )
    from sim_worker.disturbance import DisturbanceConfig
    from sim_worker.rollout import RolloutConfig, run_rollout
    from sim_worker.run_dir import RunDir, default_run_dir
    from trainer.learner import METRICS_FILE

    t_start = time.perf_counter()
    run = RunDir(cfg.run_dir or default_run_dir("train", cfg.suite)).create()
    resumed = _check_resumable(run, cfg)
    run.write_json(run.config, cfg.model_dump(mode="json"))
    timings: dict[str, float] = {}
    tasks, eval_tasks = cfg.train_tasks, cfg.evaluated_tasks
    common = dict(
        policy_server=cfg.policy_server,
        suite=cfg.suite,
        workers=cfg.workers,
        backend=cfg.backend,
        backend_options=cfg.backend_options,
        max_steps=cfg.max_steps,
        recovery=cfg.recovery,
    )

    from sim_worker.env import critic_dim

    privileged_dim = critic_dim()  # one size for every task
    if cfg.trainer is not None:  # fail before minutes of reference collection
        _check_trainer(cfg, privileged_dim)

    # 1. reference libraries
    t0 = time.perf_counter()
    from services.action_server.backend import create_backend

    backend_name = create_backend(cfg.backend, **cfg.backend_options).metadata().policy_name
    without_library = _collect_missing_references(
        cfg, backend_name, sorted({*tasks, *eval_tasks}), common, run, progress
    )
    timings["references_s"] = time.perf_counter() - t0

    # 2. training
    t0 = time.perf_counter()
    train_disturbance = {
        "standard": DisturbanceConfig(),
        "disturbance": DisturbanceConfig(enabled=True),
        "mix": DisturbanceConfig(enabled=True, probability=0.5),
    }[cfg.train_setting]
    warm = None
    if cfg.warm_start != "none":
        if cfg.trainer is not None:
            raise ValueError("--warm-start starts the trainer's first checkpoint; it cannot join a running --trainer")
        from agentic_exec.method.imitation import ImitationConfig
        from experiments.warm_start import warm_start

        warm_file = run.path / "warm_start.json"
        teacher_cfg = RolloutConfig(
            **common,
            tasks=tasks,
            episodes=math.ceil(cfg.warm_start_episodes / len(tasks)),
            seed=_train_seed(cfg) + 3,
            explore=True,
            supervisor=cfg.warm_start,
            references_dir=cfg.references,
            disturbance=train_disturbance,
            run_dir=run.path / "warm_start",
            save_episodes=True,
        )
        if warm_file.is_file():  # written after its student became the trainer's first checkpoint
            warm = json.loads(warm_file.read_text())
            log.info("the warm start was done before (%s): going on from its student", warm_file, extra=NOTICE)
        else:
            # its rounds' rollouts resume by themselves; metrics rows of a cut-off one would come twice
            (run.path / "checkpoints" / METRICS_FILE).unlink(missing_ok=True)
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
                    tasks=eval_tasks,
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
        # A joined trainer may have trained before this run. Ours holds only this run's decisions (the
        # warm start's count, and those of an interrupted earlier part it resumed from).
        start = client.status().decisions if cfg.trainer is not None else 0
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
        episodes = max(math.ceil(cfg.workers / len(tasks)), 1, math.ceil(cfg.decisions / 10 / len(tasks)))
        train_cfg = RolloutConfig(
            **common,
            tasks=tasks,
            episodes=episodes,
            round_robin=cfg.task_block if len(tasks) > 1 else 0,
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
                tasks=eval_tasks,
                episodes=cfg.eval_episodes,
                seed=cfg.seed,
                supervisor=policy,
                references_dir=cfg.references,
                disturbance=disturbance,
                run_dir=out.path,
                save_facts=True,  # its decisions get degradation labels when `eval --adopt` takes it in
            )
            run_rollout(eval_cfg, progress=progress)
            results[setting][policy_name] = out.read_episodes()
    timings["evaluation_s"] = time.perf_counter() - t0
    rows = compare_tasks(results, eval_tasks)
    pooled = [r for r in rows if r["task"] == (POOLED if len(eval_tasks) > 1 else eval_tasks[0])]
    by_outcome = modes_by_outcome(results)
    held_out = "" if eval_tasks == tasks else f", evaluated on tasks {format_task_range(eval_tasks)}"
    title = f"{cfg.suite} tasks {format_task_range(tasks)}{held_out}, {status.decisions} training decisions"
    bars, figsize = task_groups(rows)
    plot_comparison(bars, run.success_plot, title, figsize)
    train_setting = "standard" if cfg.train_setting == "standard" else "disturbance"
    references = {
        f"{r['policy']}, evaluated ({r['setting']})": r["rate"]
        for r in pooled
        if r["policy"] == ALWAYS_EXECUTE and r["setting"] == train_setting
    }
    plot_training_curve(run.path / "checkpoints" / METRICS_FILE, run.path / "training_curve.png", title, references)
    timings["wall_s"] = time.perf_counter() - t_start
    summary = {
        "suite": cfg.suite,
        "task": tasks[0] if len(tasks) == 1 else None,
        "tasks": tasks,
        "eval_tasks": eval_tasks,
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
        "resumed": resumed,
        "without_library": {str(t): why for t, why in without_library.items()},
    }
    run.write_json(run.summary, summary)
    return summary


#: TrainConfig fields a resumed run may change: where things run, not what is learned or measured.
RESUME_FREE = ("workers", "policy_server", "run_dir")


def _check_resumable(run, cfg: TrainConfig) -> bool:
    """Whether `run` holds an earlier part of this run (its config.json): then finished work is
    not done again (references, warm-start rounds, training episodes, evaluation episodes) and
    the trainer resumes from its newest checkpoint. ValueError when that part had other settings."""
    if not run.config.is_file():
        return False
    try:
        before = json.loads(run.config.read_text())
    except json.JSONDecodeError:
        return False  # cut off while being written: nothing ran after it
    now = cfg.model_dump(mode="json")
    # a setting newer than the interrupted part's code is fine at its default, which that code had
    defaults = TrainConfig().model_dump(mode="json")
    before = {**{k: v for k, v in defaults.items() if k not in before}, **before}
    detail = setting_changes(before, now, RESUME_FREE)
    if detail:
        raise ValueError(
            f"{run.path} holds a train run with other settings ({detail}): run it with those settings to resume "
            "it, or choose another --run-dir"
        )
    log.info("resuming the train run in %s: finished work is not done again", run.path, extra=NOTICE)
    return True


def _collect_missing_references(
    cfg: TrainConfig, backend_name: str, tasks: list[int], common, run, progress
) -> dict[int, str]:
    """A reference library for every task in `tasks` that has none in cfg.references. A task
    whose frozen policy succeeded too rarely to fill one goes on without (q_global held at 1,
    as `eval` runs it), with a warning: task -> why, for the summary. Such a task is not tried
    again, by a resumed run or a later one, while the collection's record of it
    (`sim_worker.collect.unfilled_record`) stays in cfg.references."""
    from agentic_exec.method.references import library_filename
    from sim_worker.collect import CollectConfig, collect_references, read_unfilled
    from sim_worker.rollout import RolloutConfig

    absent = [t for t in tasks if not (cfg.references / library_filename(backend_name, cfg.suite, t)).is_file()]
    # A task an earlier collection could not fill is not tried again: its frozen policy
    # rarely succeeds there, and trying costs hours on long-horizon suites.
    unfilled = {t: r for t in absent if (r := read_unfilled(cfg.references, backend_name, cfg.suite, t))}
    without = {
        t: f"{r.get('successes')} of {r.get('attempted')} reference episodes succeeded in an earlier collection, "
        f"{r.get('needed')} needed; delete {r['path']} to collect again"
        for t, r in unfilled.items()
    }
    missing = [t for t in absent if t not in unfilled]
    if missing:
        what = f"{backend_name} / {cfg.suite} tasks {format_task_range(missing)}"
        log.info("no reference library for %s: collecting them", what, extra=NOTICE)
        rollout = RolloutConfig(
            **common, tasks=missing, run_dir=run.path / "references", seed=cfg.seed + 2, save_episodes=True
        )
        collect = CollectConfig(rollout=rollout, successes=cfg.reference_successes, out_dir=cfg.references)
        without |= {
            row["task"]: f"{row['successes']} of {row['attempted']} reference episodes succeeded, "
            f"{cfg.reference_successes} needed"
            for row in collect_references(collect, progress=progress)
            if not row["library"]
        }
    without = dict(sorted(without.items()))
    for task, why in without.items():
        log.warning("%s task %d has no reference library (%s): it runs with q_global held at 1", cfg.suite, task, why)
    return without


def _train_seed(cfg: TrainConfig) -> int:
    return cfg.seed if cfg.train_seed is None else cfg.train_seed


def _next_round(cfg, episodes: int):
    """The next training round: later initial states and seeds, its own directory."""
    index = int(cfg.run_dir.name.removeprefix("round")) + 1
    return cfg.replace(first_episode=cfg.first_episode + episodes, run_dir=cfg.run_dir.with_name(f"round{index:02d}"))


@contextlib.contextmanager
def _trainer(cfg: TrainConfig, run, privileged_dim: int):
    """The trainer's address: cfg.trainer (checked to fit the critic input) or a trainer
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
        cfg.task_id,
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
        task_id=cfg.task_id,
        seed=_train_seed(cfg),
    )


def _check_trainer(cfg: TrainConfig, privileged_dim: int) -> None:
    """A joined trainer must train a critic of this input size (an older trainer's critic took a
    task's own object poses); ValueError otherwise."""
    from trainer.client import TrainerClient

    with TrainerClient(cfg.trainer) as client:
        have = client.current_policy_meta().network.privileged_dim
    if have != privileged_dim:
        raise ValueError(
            f"trainer {cfg.trainer} has a critic input of {have}; the task-independent critic vector "
            f"(sim_worker.critic) has {privileged_dim}: start a new trainer on a fresh checkpoint directory"
        )

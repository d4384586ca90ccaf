"""Training a Diffusion Policy (`agentic-exec train-policy diffusion`) on one task's demonstrations,
or one task-conditioned policy on the demonstrations of several tasks (a suite's).

Samples are windows of a demonstration: at step t, the observations at t - k * obs_stride
(k = obs_horizon - 1 ... 0; before the start, the first one) and the actions t ... t +
pred_horizon - 1 (after the end, the last one), for every t from 0 to T - action_horizon, so
each window's executed part lies inside the demonstration (the reference implementation's
padding). The objective is DDPM's (`DiffusionPolicy.loss`); AdamW with warm-up and a cosine
learning rate; EMA weights (`diffusers.training_utils.EMAModel`, warm-up power 0.75 as in the
reference) are the ones saved. The schedule's progress is the larger of steps done / `steps`
and time spent / `time_limit_s`, so a slow machine still anneals and ends within the limit.
An interrupted run resumes where its last checkpoint left it (`resume.py`).

Several tasks: the observation vector is the union of the tasks' keys (proprioception, then
every object key in sorted order), a key a task's scene lacks zero for that task; each window
carries its task's index, whose learned embedding conditions the network; windows are drawn
uniformly over all tasks' windows (a task with longer or more demonstrations gets more).
"""

from __future__ import annotations

import json
import logging
import math
import time
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import torch

from agentic_exec.demos import (
    PROPRIO_KEYS,
    DemoError,
    DemoSet,
    feature,
    has_feature,
    is_object_position,
    load_demos,
    merge_demos,
    observation_matrix,
)
from agentic_exec.logs import NOTICE
from services.backends.diffusion.policy import DiffusionPolicy, MinMaxNormalizer, save_policy
from services.backends.diffusion.resume import (
    RESUME_FILE,
    SUMMARY_FILE,
    TrainingState,
    finished_summary,
    kept_losses,
    load_state,
    save_state,
)
from services.backends.diffusion.settings import DiffusionConfig, TrainPolicyConfig

log = logging.getLogger(__name__)


class WindowSampler:
    """Training windows of a demonstration set (see the module docstring), gathered by index;
    for a task-conditioned config, of one set per task of `config.tasks`, in that order."""

    def __init__(self, demos: DemoSet | Sequence[DemoSet], keys: list[str], config: DiffusionConfig):
        self.config = config
        sets = [demos] if isinstance(demos, DemoSet) else list(demos)
        if len(sets) != max(len(config.tasks), 1):
            raise ValueError(f"{len(sets)} demonstration sets for the {len(config.tasks) or 1} tasks of the config")
        items = [(i, d) for i, one in enumerate(sets) for d in one.demos]
        zeros = [config.zero_keys(task) for task in config.tasks] or [{}]
        obs = [observation_matrix(d, keys, zeros[i]) for i, d in items]
        actions = [np.asarray(d.actions, dtype=np.float32) for _, d in items]
        bad = [
            d.name for (_, d), a in zip(items, actions, strict=True) if a.ndim != 2 or a.shape[1] != config.action_dim
        ]
        if bad:
            raise ValueError(f"demonstrations {bad} do not have actions of shape [T, {config.action_dim}]")
        self.obs = np.concatenate(obs)
        self.actions = np.concatenate(actions)
        index, offset = [], 0
        for (task, _), a in zip(items, actions, strict=True):
            n = len(a)
            last = max(n - config.action_horizon, 0)
            rows = [np.full(last + 1, offset), np.arange(last + 1), np.full(last + 1, n), np.full(last + 1, task)]
            index.append(np.stack(rows, axis=1))
            offset += n
        self.index = np.concatenate(index)  # rows (demo start, t, demo length, task index)
        sizes = config.obs_sizes or [feature_size(items[0][1], k) for k in keys]
        ends = np.cumsum(sizes)
        # per task: the observation columns holding a position of an object its scene has
        self.position_columns = [
            np.concatenate(
                [np.arange(end - n, end) for k, n, end in zip(keys, sizes, ends, strict=True)
                 if is_object_position(k) and k not in zero] or [np.zeros(0, int)]
            )
            for zero in zeros
        ]  # fmt: skip

    def __len__(self) -> int:
        return len(self.index)

    def gather(
        self, rows: np.ndarray, restart: np.ndarray | None = None, offsets: np.ndarray | None = None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """(observation histories [B, obs_horizon, obs_dim], action sequences [B, pred_horizon, 7]).
        `restart` [B] bool: those windows see the current observation in every history slot, as
        the policy does right after a mid-episode Reset. `offsets` [B, obs_dim]: added to every
        history slot of its window (`position_noise`). Their task indices: `tasks(rows)`."""
        c = self.config
        start, t, n = (self.index[rows, i][:, None] for i in range(3))
        back = np.arange(c.obs_horizon - 1, -1, -1)[None, :] * c.obs_stride
        obs_idx = start + np.maximum(t - back, 0)
        if restart is not None:
            obs_idx = np.where(restart[:, None], obs_idx[:, -1:], obs_idx)
        act_idx = start + np.minimum(t + np.arange(c.pred_horizon)[None, :], n - 1)
        obs = self.obs[obs_idx]
        if offsets is not None:
            obs = obs + offsets[:, None, :].astype(np.float32)
        return torch.from_numpy(obs), torch.from_numpy(self.actions[act_idx])

    def position_noise(self, rows: np.ndarray, std: float, rng: np.random.Generator) -> np.ndarray:
        """Offsets [B, obs_dim] for `gather`: N(0, std) on the object position columns of each
        window's task, zero elsewhere (the robot's own state, keys the task's scene lacks)."""
        offsets = np.zeros((len(rows), self.obs.shape[1]), np.float32)
        draws = rng.normal(0.0, std, offsets.shape).astype(np.float32)
        tasks = self.index[rows, 3]
        for task, columns in enumerate(self.position_columns):
            mine = np.flatnonzero(tasks == task)
            offsets[np.ix_(mine, columns)] = draws[np.ix_(mine, columns)]
        return offsets

    def tasks(self, rows: np.ndarray) -> torch.Tensor | None:
        """The windows' task indices [B], or None for a policy of one task."""
        return torch.from_numpy(self.index[rows, 3]) if self.config.tasks else None


def demo_files(paths: Sequence[Path]) -> list[Path]:
    """The files `--demos` names: each file itself, each directory's *.hdf5 files in sorted order."""
    files = []
    for path in paths:
        if path.is_dir():
            found = sorted(path.glob("*.hdf5"))
            if not found:
                raise DemoError(f"{path}: a directory without demonstration files (*.hdf5)")
            files.extend(found)
        else:
            files.append(path)
    return files


def task_sets(sets: Sequence[DemoSet]) -> list[tuple[str, DemoSet]]:
    """(task id, its demonstrations) per task among `sets`, in order of first appearance; files
    of one task (the same problem_info) merge. Several tasks need each file's task id, which
    record-demos writes; a LIBERO dataset does not carry one."""
    groups: dict[str, list[DemoSet]] = {}
    for one in sets:
        groups.setdefault(json.dumps(one.attrs.get("problem_info"), sort_keys=True), []).append(one)
    out = []
    for members in groups.values():
        ours = members[0].attrs.get("agentic_exec")
        task_id = ours.get("task_id") if isinstance(ours, dict) else None
        if len(groups) > 1 and not task_id:
            raise DemoError(
                f"{members[0].path}: names no task id (record-demos files do): a policy of several tasks needs "
                "each file's task"
            )
        out.append((task_id or "", merge_demos(members)))
    ids = [task_id for task_id, _ in out]
    if len(set(ids)) < len(ids):
        raise DemoError(f"files of different tasks name the same task id: {ids}")
    return out


def feature_size(demo, key: str) -> int:
    """How many numbers observation key `key` holds per step of `demo`."""
    return int(feature(demo.obs, key).reshape(len(demo), -1).shape[1])


def union_keys(sets: Sequence[DemoSet], relative: bool = False) -> tuple[list[str], list[int]]:
    """The observation keys of a task-conditioned policy over `sets` (each set's default policy
    keys: proprioception first, then every other key in sorted order; `relative`: positions seen
    from the gripper) and their sizes."""
    sizes: dict[str, int] = {}
    for one in sets:
        for key in one.default_policy_keys(relative):
            sizes.setdefault(key, feature_size(one.demos[0], key))
    proprio = [k for k in PROPRIO_KEYS if k in sizes]
    keys = proprio + sorted(k for k in sizes if k not in proprio)
    return keys, [sizes[k] for k in keys]


def learning_rate(cfg: TrainPolicyConfig, step: int, progress: float) -> float:
    """Linear warm-up over warmup_steps, then cosine from lr to 0 over the run's progress."""
    if step < cfg.warmup_steps:
        return cfg.lr * (step + 1) / cfg.warmup_steps
    return cfg.lr * 0.5 * (1 + math.cos(math.pi * min(progress, 1.0)))


def train_policy(cfg: TrainPolicyConfig, progress: bool = True) -> dict:
    """Train, write the checkpoint, loss curve and log; returns a summary."""
    from diffusers.training_utils import EMAModel
    from tqdm import tqdm

    done = finished_summary(cfg.out, cfg.to_dict()) if cfg.resume else None
    if done is not None:
        log.info("%s: this training finished already (%d steps); nothing to do", cfg.out, done["steps"], extra=NOTICE)
        return done
    torch.set_num_threads(cfg.threads)
    torch.manual_seed(cfg.seed)
    rng = np.random.default_rng(cfg.seed)
    t_start = time.perf_counter()
    files = demo_files(cfg.demos)
    tasks = task_sets([load_demos(path) for path in files])
    sets = [one for _, one in tasks]
    if len(tasks) == 1:
        demos = sets[0]
        keys = list(cfg.obs_keys) if cfg.obs_keys else demos.default_policy_keys(cfg.relative_objects)
        obs_dim = int(observation_matrix(demos.demos[0], keys).shape[1])
        config = cfg.policy_config(keys, obs_dim)
    else:
        keys, sizes = union_keys(sets, cfg.relative_objects)
        if cfg.obs_keys:
            known = dict(zip(*union_keys(sets), strict=True)) | dict(zip(*union_keys(sets, True), strict=True))
            unknown = sorted(set(cfg.obs_keys) - set(known))
            if unknown:
                raise DemoError(f"obs_keys {unknown} are in none of the demonstration files")
            sizes = [known[k] for k in cfg.obs_keys]
            keys = list(cfg.obs_keys)
        task_keys = {task_id: [k for k in keys if has_feature(one.obs_keys, k)] for task_id, one in tasks}
        ids = [task_id for task_id, _ in tasks]
        config = cfg.policy_config(keys, sum(sizes), tasks=ids, task_keys=task_keys, obs_sizes=sizes)
        obs_dim = config.obs_dim
    sampler = WindowSampler(sets, keys, config)
    policy = DiffusionPolicy(config, MinMaxNormalizer.fit(sampler.obs), MinMaxNormalizer.fit(sampler.actions))
    network = policy.network.train()
    optimizer = torch.optim.AdamW(network.parameters(), lr=cfg.lr, betas=(0.95, 0.999), weight_decay=1e-6)
    ema = EMAModel(
        network.parameters(), decay=0.9999, use_ema_warmup=True, inv_gamma=1.0, power=cfg.ema_power, foreach=True
    )
    settings = cfg.to_dict()
    notes = {
        "demos": [str(path) for path in files],
        "demonstrations": sum(len(one.demos) for one in sets),
        "samples": len(sampler),
        # a policy of one task serves that task; a task-conditioned one those of config.tasks
        "task_id": tasks[0][0] or None if len(tasks) == 1 else None,
        "problem_info": sets[0].attrs.get("problem_info") if len(tasks) == 1 else None,
        "train": settings,
    }
    cfg.out.mkdir(parents=True, exist_ok=True)
    state = load_state(cfg.out, settings) if cfg.resume else None
    step, spent = 0, 0.0  # steps done and training seconds spent before this process
    if state is not None:
        network.load_state_dict(state.network)
        optimizer.load_state_dict(state.optimizer)
        ema.load_state_dict(state.ema)
        rng.bit_generator.state = state.rng
        torch.set_rng_state(state.torch_rng)
        step, spent = state.step, state.elapsed_s
        log.info("resuming %s at step %d of %d (%.0f s trained)", cfg.out, step, cfg.steps, spent, extra=NOTICE)
    losses = kept_losses(cfg.out / "losses.jsonl", step)
    log_file = (cfg.out / "losses.jsonl").open("a" if step else "w")
    load_s = time.perf_counter() - t_start
    t_loop = time.perf_counter()
    last_save = t_loop

    def trained_s() -> float:
        return spent + time.perf_counter() - t_loop

    def save(done: int, resumable: bool = True) -> None:
        # The EMA weights go into the checkpoint; training continues on the raw ones.
        ema.store(network.parameters())
        ema.copy_to(network.parameters())
        save_policy(policy, cfg.out, {**notes, "steps_done": done, "train_s": trained_s()})
        ema.restore(network.parameters())
        if resumable:
            log_file.flush()
            raw = TrainingState(
                done, trained_s(), network.state_dict(), optimizer.state_dict(), ema.state_dict(),
                rng.bit_generator.state, torch.get_rng_state(), settings,
            )  # fmt: skip
            save_state(cfg.out, raw)

    bar = tqdm(
        total=cfg.steps, initial=step, desc="train diffusion policy", unit="step", disable=not progress,
        dynamic_ncols=True,
    )  # fmt: skip
    between_steps = True  # a Ctrl-C inside a step leaves weights and step count apart: not saved then
    try:
        while step < cfg.steps:
            elapsed = trained_s()
            if elapsed >= cfg.time_limit_s:
                limit = cfg.time_limit_s
                log.info("time limit %.0f s reached after %d of %d steps", limit, step, cfg.steps, extra=NOTICE)
                break
            lr = learning_rate(cfg, step, max(step / cfg.steps, elapsed / cfg.time_limit_s))
            for group in optimizer.param_groups:
                group["lr"] = lr
            between_steps = False
            rows = rng.integers(0, len(sampler), cfg.batch_size)
            # drawn only when asked for, so runs without it keep their random stream
            restart = rng.random(cfg.batch_size) < cfg.restart_prob if cfg.restart_prob > 0 else None
            offsets = sampler.position_noise(rows, cfg.object_noise, rng) if cfg.object_noise > 0 else None
            obs, actions = sampler.gather(rows, restart, offsets)
            loss = policy.loss(obs, actions, task=sampler.tasks(rows))
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            optimizer.step()
            ema.step(network.parameters())
            step += 1
            between_steps = True
            losses.append(loss.item())
            log_file.write(json.dumps({"step": step, "loss": losses[-1], "lr": lr, "t": round(elapsed, 2)}) + "\n")
            bar.update(1)
            if step % 10 == 0:
                log_file.flush()
                bar.set_postfix(loss=f"{np.mean(losses[-50:]):.4f}", lr=f"{lr:.1e}")
            if time.perf_counter() - last_save >= cfg.save_every_s:
                save(step)
                last_save = time.perf_counter()
    except KeyboardInterrupt:
        if between_steps:
            save(step)  # Ctrl-C: the same command resumes from here
        raise
    finally:
        bar.close()
        log_file.close()
    train_s = trained_s()
    save(step, resumable=False)
    (cfg.out / RESUME_FILE).unlink(missing_ok=True)
    plot_losses(losses, cfg.out / "loss_curve.png")
    summary = {
        "out": str(cfg.out),
        "steps": step,
        "train_s": train_s,
        "s_per_step": train_s / max(step, 1),
        "load_s": load_s,
        "demonstrations": notes["demonstrations"],
        "tasks": list(config.tasks),
        "samples": len(sampler),
        "obs_dim": obs_dim,
        "obs_keys": keys,
        "parameters": sum(p.numel() for p in network.parameters()),
        "first_loss": float(np.mean(losses[:20])) if losses else None,
        "final_loss": float(np.mean(losses[-100:])) if losses else None,
    }
    (cfg.out / SUMMARY_FILE).write_text(json.dumps(summary, indent=2))
    return summary


def plot_losses(losses: list[float], path: Path) -> None:
    """Loss per step (faint) and its running mean over 50 steps, log scale."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4))
    if losses:
        steps = np.arange(1, len(losses) + 1)
        ax.plot(steps, losses, alpha=0.25, lw=0.8, label="batch loss")
        window = min(50, len(losses))
        smooth = np.convolve(losses, np.ones(window) / window, mode="valid")
        ax.plot(steps[window - 1 :], smooth, lw=1.5, label=f"mean of {window}")
        ax.set_yscale("log")
        ax.legend()
    ax.set_xlabel("step")
    ax.set_ylabel("DDPM noise-prediction MSE")
    ax.set_title("Diffusion Policy training loss")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)

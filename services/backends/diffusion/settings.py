"""Settings of the Diffusion Policy: what a trained policy is (`DiffusionConfig`, stored in a
checkpoint's config.json) and how one is trained (`TrainPolicyConfig`, the options of
`agentic-exec train-policy diffusion`). No torch here, so the command line starts fast.
"""

from __future__ import annotations

from pathlib import Path

from pydantic import Field, field_validator

from agentic_exec.config import Config


class DiffusionConfig(Config):
    """What a trained policy is: its inputs, horizons, network and noise schedule."""

    obs_keys: list[str]
    """Observation keys (agentic_exec.demos.demo_observation), concatenated in this order."""
    obs_dim: int = Field(gt=0)
    """Size of one step's observation vector."""
    action_dim: int = 7
    obs_horizon: int = Field(default=2, ge=1)
    """Observations the policy conditions on: the current one and obs_horizon - 1 earlier ones."""
    obs_stride: int = Field(default=8, ge=1)
    """Control steps between those observations. The policy sees only the observation at the start of each
    chunk (the worker asks when its queue runs dry), so this equals action_horizon: the earlier one is the
    previous chunk's."""
    pred_horizon: int = Field(default=16, ge=1)
    """Actions predicted per sample, from the current step on."""
    action_horizon: int = Field(default=8, ge=1)
    """Actions executed of each prediction (the backend's chunk size)."""
    channels: tuple[int, ...] = (32, 64, 128)
    """U-Net channels per level."""
    step_embed_dim: int = 64
    kernel_size: int = 5
    train_timesteps: int = Field(default=100, ge=2)
    """DDPM diffusion steps of training."""
    inference_steps: int = Field(default=10, ge=1)
    """DDIM denoising steps when sampling."""
    beta_schedule: str = "squaredcos_cap_v2"
    tasks: list[str] = []
    """Task ids (suite/index) of a task-conditioned policy, in the order of their embeddings; empty:
    a policy of one task, without a task input."""
    task_keys: dict[str, list[str]] = {}
    """Per task of `tasks`: the obs_keys its demonstrations had (objects of its scene); the others
    are zeros in its observation vector."""
    obs_sizes: list[int] = []
    """Per obs_key of a task-conditioned policy: its size (to fill a key a task lacks with zeros)."""
    task_embed_dim: int = Field(default=16, ge=1)
    """Size of the learned task embedding of a task-conditioned policy."""

    def check(self) -> list[str]:
        problems = []
        if self.tasks:
            if sorted(self.task_keys) != sorted(self.tasks):
                problems.append("task_keys must name exactly the tasks")
            elif any(set(keys) - set(self.obs_keys) for keys in self.task_keys.values()):
                problems.append("task_keys may name only obs_keys")
            if len(self.obs_sizes) != len(self.obs_keys) or sum(self.obs_sizes) != self.obs_dim:
                problems.append("obs_sizes must give one size per obs_key, summing to obs_dim")
        if self.action_horizon > self.pred_horizon:
            problems.append(f"action_horizon ({self.action_horizon}) must be <= pred_horizon ({self.pred_horizon})")
        levels = 2 ** (len(self.channels) - 1)
        if self.pred_horizon % levels:
            problems.append(
                f"pred_horizon {self.pred_horizon} must be divisible by {levels} for channels {self.channels}"
            )
        if self.inference_steps > self.train_timesteps:
            problems.append(f"inference_steps must be <= train_timesteps ({self.train_timesteps})")
        return problems

    def zero_keys(self, task_id: str) -> dict[str, int]:
        """key -> size of the obs_keys the demonstrations of `task_id` lacked: zeros in its
        observation vectors, in training and when served (empty for a policy of one task)."""
        if not self.tasks:
            return {}
        present = set(self.task_keys[task_id])
        return {k: n for k, n in zip(self.obs_keys, self.obs_sizes, strict=True) if k not in present}

    def unet(self):
        """The network's `UNetConfig`."""
        from services.backends.diffusion.network import UNetConfig

        return UNetConfig(
            action_dim=self.action_dim,
            cond_dim=self.obs_horizon * self.obs_dim,
            channels=tuple(self.channels),
            step_embed_dim=self.step_embed_dim,
            kernel_size=self.kernel_size,
            tasks=len(self.tasks),
            task_embed_dim=self.task_embed_dim if self.tasks else 0,
        )

    def scheduler_config(self) -> dict:
        """The diffusers scheduler arguments shared by training (DDPM) and sampling (DDIM)."""
        return {
            "num_train_timesteps": self.train_timesteps,
            "beta_schedule": self.beta_schedule,
            "clip_sample": True,
            "prediction_type": "epsilon",
        }


class TrainPolicyConfig(Config):
    """A Diffusion Policy training run: on the demonstrations of one task, or of several tasks for one
    task-conditioned policy."""

    @field_validator("demos", mode="before")
    @classmethod
    def _one_or_more(cls, value):
        return [value] if isinstance(value, str | Path) else value

    demos: list[Path] = Field(min_length=1)
    """Demonstration files (record-demos output, or LIBERO / robomimic low-dim HDF5 files) or directories of
    them; repeat the option for several. Files of one task train a policy of that task (e.g. clean and pushed
    recordings together); files of several tasks (a suite's directory) train one task-conditioned policy
    for all of them."""
    out: Path
    """Output directory: config.json + model.safetensors (the checkpoint), loss_curve.png, losses.jsonl."""
    steps: int = Field(default=20000, gt=0)
    """Gradient steps (fewer when time_limit_s runs out first; about 0.07 s each on 2 quiet cores with the defaults)."""
    time_limit_s: float = Field(default=1680.0, gt=0)
    """Wall-clock limit of the training loop, seconds, over all parts of a resumed run (default 28 min: the whole
    command within 30 on 2 cores)."""
    batch_size: int = Field(default=64, gt=0)
    """Windows per step."""
    lr: float = Field(default=3e-4, gt=0)
    """Peak learning rate (AdamW, betas 0.95/0.999, weight decay 1e-6, as the reference)."""
    warmup_steps: int = Field(default=200, ge=0)
    ema_power: float = Field(default=0.75, gt=0)
    """EMA warm-up power: decay = 1 - (1 + step) ** -power, capped at 0.9999."""
    obs_keys: list[str] | None = None
    """Observation keys; None: the file's proprioceptive keys then its object keys (DemoSet.default_policy_keys).
    A key <body>_pos_rel is that body's position minus the gripper's (ee_pos), computed, not stored."""
    relative_objects: bool = False
    """Observe every object's position relative to the gripper (<body>_pos_rel = <body>_pos - ee_pos) instead of
    in the world frame (without --obs-keys): what the policy sees of an object is then where it is from the
    gripper, not where it stands on the table, so an object a push moved asks for the approach the
    demonstrations made to it (docs/diffusion_policy.md)."""
    channels: tuple[int, ...] = (32, 64, 128)
    """U-Net channels per level (1.35M parameters with the defaults)."""
    kernel_size: int = 5
    step_embed_dim: int = 64
    obs_horizon: int = 2
    pred_horizon: int = 16
    action_horizon: int = 8
    inference_steps: int = 10
    """DDIM steps the saved policy samples with."""
    threads: int = Field(default=1, ge=1)
    """torch CPU threads; on shared cores more than one can be many times slower (docs/diffusion_policy.md)."""
    restart_prob: float = Field(default=0.0, ge=0.0, le=1.0)
    """Fraction of training windows whose earlier observations are all replaced by the current one: what
    the backend gives the policy after a mid-episode Reset (every rollback restarts it with an empty
    observation history), which plain windows show only at a demonstration's start. 0: none."""
    object_noise: float = Field(default=0.0, ge=0.0)
    """Standard deviation, metres, of Gaussian noise added to every object position the policy observes
    (world or gripper-relative, not the robot's own state) in each training window, one offset per object and
    window, the same at every step of its history; the actions stay the demonstrator's. The policy is shown
    objects a little off where they stood, as after a push that nudged them. 0: none."""
    task_embed_dim: int = Field(default=16, ge=1)
    """Size of the learned task embedding when the demonstrations are of several tasks."""
    seed: int = 0
    save_every_s: float = Field(default=120.0, gt=0)
    """Seconds between checkpoints written during training (the last one is written at the end); each comes
    with the state an interrupted run resumes from."""
    resume: bool = True
    """Continue the interrupted training that `out` holds (the same command, run again, goes on from its last
    checkpoint, with the same batches an uninterrupted run would have drawn); --no-resume starts over."""

    def policy_config(self, obs_keys: list[str], obs_dim: int, **tasks) -> DiffusionConfig:
        """The policy's settings; `tasks`: the task fields of a task-conditioned one (tasks,
        task_keys, obs_sizes)."""
        return DiffusionConfig(
            obs_keys=obs_keys,
            obs_dim=obs_dim,
            task_embed_dim=self.task_embed_dim,
            **tasks,
            obs_horizon=self.obs_horizon,
            obs_stride=self.action_horizon,
            pred_horizon=self.pred_horizon,
            action_horizon=self.action_horizon,
            channels=self.channels,
            step_embed_dim=self.step_embed_dim,
            kernel_size=self.kernel_size,
            inference_steps=self.inference_steps,
        )

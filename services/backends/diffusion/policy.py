"""The Diffusion Policy as a model: min-max normalisation, action sampling and the
checkpoint format (safetensors weights + config.json; docs/diffusion_policy.md#checkpoint).

Noise schedules and the DDIM sampler are `diffusers`' (`DDPMScheduler` trains, `DDIMScheduler`
samples with the same betas); the network is `network.ConditionalUnet1D`.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import torch

from services.backends.diffusion.network import ConditionalUnet1D
from services.backends.diffusion.settings import DiffusionConfig

FORMAT_NAME = "agentic_exec.diffusion_policy"
FORMAT_VERSION = 1
CONFIG_FILE = "config.json"
WEIGHTS_FILE = "model.safetensors"
#: Dimensions whose range in the data is below this are mapped to 0 (they carry no information).
RANGE_EPS = 1e-4


class CheckpointError(ValueError):
    """A checkpoint that cannot be loaded; the message names the path and what is wrong."""


class MinMaxNormalizer:
    """x -> [-1, 1] per dimension from the data's min and max (the reference implementation's
    "limits" mode); a dimension with range below RANGE_EPS maps to 0 and back to its value."""

    def __init__(self, low: np.ndarray, high: np.ndarray):
        self.low = np.asarray(low, dtype=np.float32)
        self.high = np.asarray(high, dtype=np.float32)
        span = self.high - self.low
        constant = span < RANGE_EPS
        self.scale = np.where(constant, 1.0, 2.0 / np.where(constant, 1.0, span)).astype(np.float32)
        self.offset = np.where(constant, -self.low, -1.0 - self.scale * self.low).astype(np.float32)

    @classmethod
    def fit(cls, data: np.ndarray) -> MinMaxNormalizer:
        data = np.asarray(data, dtype=np.float32).reshape(-1, np.shape(data)[-1])
        return cls(data.min(axis=0), data.max(axis=0))

    def normalize(self, x):
        if torch.is_tensor(x):
            return x * torch.as_tensor(self.scale, device=x.device) + torch.as_tensor(self.offset, device=x.device)
        return np.asarray(x, dtype=np.float32) * self.scale + self.offset

    def unnormalize(self, y):
        if torch.is_tensor(y):
            return (y - torch.as_tensor(self.offset, device=y.device)) / torch.as_tensor(self.scale, device=y.device)
        return (np.asarray(y, dtype=np.float32) - self.offset) / self.scale

    def tensors(self, prefix: str) -> dict[str, torch.Tensor]:
        return {f"{prefix}.min": torch.from_numpy(self.low.copy()), f"{prefix}.max": torch.from_numpy(self.high.copy())}


class DiffusionPolicy:
    """A trained (or training) policy: network, normalisers and noise schedulers.

    `sample(obs_history)` takes raw observation vectors [B, obs_horizon, obs_dim] (oldest first)
    and returns raw actions [B, pred_horizon, action_dim], denoised from Gaussian noise with DDIM
    in `config.inference_steps` steps; `generator` makes it reproducible, and a list of B
    generators draws each sample's noise from its own (one noise stream per episode). A
    task-conditioned policy (`config.tasks`) also takes each sample's task index."""

    def __init__(self, config: DiffusionConfig, obs_norm: MinMaxNormalizer, action_norm: MinMaxNormalizer):
        from diffusers import DDIMScheduler, DDPMScheduler

        self.config = config
        self.obs_norm = obs_norm
        self.action_norm = action_norm
        self.network = ConditionalUnet1D(config.unet())
        self.train_scheduler = DDPMScheduler(**config.scheduler_config())
        self.sampler = DDIMScheduler(**config.scheduler_config())

    def condition(self, obs_history: torch.Tensor) -> torch.Tensor:
        """Normalised, flattened observation history [B, obs_horizon * obs_dim]."""
        return self.obs_norm.normalize(obs_history).flatten(start_dim=1)

    @torch.no_grad()
    def sample(
        self, obs_history, generator: torch.Generator | list[torch.Generator] | None = None, task=None
    ) -> np.ndarray:
        c = self.config
        obs = torch.as_tensor(np.asarray(obs_history, dtype=np.float32))
        if obs.ndim != 3 or obs.shape[1:] != (c.obs_horizon, c.obs_dim):
            raise ValueError(
                f"observation history has shape {tuple(obs.shape)}; expected [B, {c.obs_horizon}, {c.obs_dim}]"
            )
        cond = self.condition(obs)
        task = self._task_indices(task, obs.shape[0])
        self.network.eval()
        if isinstance(generator, list):
            if len(generator) != obs.shape[0]:
                raise ValueError(f"{len(generator)} generators for a batch of {obs.shape[0]}")
            # Each sample's noise as it would be drawn alone, so it does not depend on its batch.
            x = torch.cat([torch.randn((1, c.pred_horizon, c.action_dim), generator=g) for g in generator])
        else:
            x = torch.randn((obs.shape[0], c.pred_horizon, c.action_dim), generator=generator)
        # A scheduler keeps its timestep list as state; a private copy makes sample() reentrant.
        sampler = type(self.sampler).from_config(self.sampler.config)
        sampler.set_timesteps(c.inference_steps)
        for t in sampler.timesteps:
            eps = self.network(x, t, cond, task)
            x = sampler.step(eps, t, x, generator=generator).prev_sample
        return self.action_norm.unnormalize(x).numpy()

    def _task_indices(self, task, batch: int) -> torch.Tensor | None:
        if not self.config.tasks:
            return None
        if task is None:
            raise ValueError(f"a policy of {len(self.config.tasks)} tasks needs each sample's task index")
        task = torch.as_tensor(np.asarray(task), dtype=torch.long).reshape(-1)
        if task.shape[0] != batch or int(task.min()) < 0 or int(task.max()) >= len(self.config.tasks):
            raise ValueError(f"task indices {task.tolist()} for a batch of {batch} and {len(self.config.tasks)} tasks")
        return task

    def loss(self, obs_history: torch.Tensor, actions: torch.Tensor, generator=None, task=None) -> torch.Tensor:
        """The DDPM objective on a batch of raw observation histories and action sequences (and,
        for a task-conditioned policy, their task indices): MSE between the noise added at a
        uniformly drawn step and the network's prediction."""
        cond = self.condition(obs_history)
        task = self._task_indices(task, obs_history.shape[0])
        target = self.action_norm.normalize(actions)
        noise = torch.randn(target.shape, generator=generator)
        steps = torch.randint(0, self.config.train_timesteps, (target.shape[0],), generator=generator)
        noisy = self.train_scheduler.add_noise(target, noise, steps)
        return torch.nn.functional.mse_loss(self.network(noisy, steps, cond, task), noise)


def save_policy(policy: DiffusionPolicy, directory: str | Path, notes: dict | None = None) -> Path:
    """Write `directory/config.json` and `directory/model.safetensors` (the network's current
    weights, so copy the EMA weights in first, and the normalisers' min and max). Each file is
    written to a temporary name and renamed."""
    import safetensors.torch

    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    tensors = {f"network.{k}": v.detach().cpu().contiguous() for k, v in policy.network.state_dict().items()}
    tensors.update(policy.obs_norm.tensors("normalizer.obs"))
    tensors.update(policy.action_norm.tensors("normalizer.action"))
    header = {"format": FORMAT_NAME, "format_version": FORMAT_VERSION, "policy": policy.config.to_dict()}
    header["notes"] = notes or {}
    tmp = directory / f".{WEIGHTS_FILE}.{os.getpid()}.tmp"
    safetensors.torch.save_file(tensors, str(tmp), metadata={"format": FORMAT_NAME})
    os.replace(tmp, directory / WEIGHTS_FILE)
    tmp = directory / f".{CONFIG_FILE}.{os.getpid()}.tmp"
    tmp.write_text(json.dumps(header, indent=2))
    os.replace(tmp, directory / CONFIG_FILE)
    return directory


def load_policy(path: str | Path) -> tuple[DiffusionPolicy, dict]:
    """(policy, config.json contents) from a checkpoint directory, or from its model.safetensors
    with config.json beside it. Raises CheckpointError, naming the path, for anything missing or
    inconsistent."""
    import safetensors.torch

    path = Path(path)
    directory = path if path.is_dir() else path.parent
    weights = path if path.is_file() else directory / WEIGHTS_FILE
    config_file = directory / CONFIG_FILE
    if not path.exists():
        raise CheckpointError(f"no diffusion policy checkpoint at {path}")
    if not config_file.is_file() or not weights.is_file():
        raise CheckpointError(f"{directory}: a diffusion policy checkpoint needs {CONFIG_FILE} and {WEIGHTS_FILE}")
    try:
        header = json.loads(config_file.read_text())
    except json.JSONDecodeError as exc:
        raise CheckpointError(f"{config_file}: not JSON: {exc}") from exc
    if not isinstance(header, dict) or header.get("format") != FORMAT_NAME:
        raise CheckpointError(f"{config_file}: not a diffusion policy config (format {FORMAT_NAME!r} expected)")
    if header.get("format_version") != FORMAT_VERSION:
        raise CheckpointError(
            f"{config_file}: format version {header.get('format_version')!r}; this code reads {FORMAT_VERSION}"
        )
    try:
        config = DiffusionConfig(**header["policy"])
    except (KeyError, TypeError, ValueError) as exc:
        raise CheckpointError(f"{config_file}: bad policy settings: {exc}") from exc
    try:
        tensors = safetensors.torch.load_file(str(weights))
    except Exception as exc:  # safetensors raises its own error types for foreign files
        raise CheckpointError(f"{weights}: not a safetensors file: {exc}") from exc
    try:
        obs_norm = MinMaxNormalizer(
            tensors.pop("normalizer.obs.min").numpy(), tensors.pop("normalizer.obs.max").numpy()
        )
        action_norm = MinMaxNormalizer(
            tensors.pop("normalizer.action.min").numpy(), tensors.pop("normalizer.action.max").numpy()
        )
    except KeyError as exc:
        raise CheckpointError(f"{weights}: lacks normaliser tensor {exc}") from exc
    if obs_norm.low.shape != (config.obs_dim,) or action_norm.low.shape != (config.action_dim,):
        raise CheckpointError(f"{weights}: normaliser sizes do not match obs_dim {config.obs_dim} / action_dim 7")
    policy = DiffusionPolicy(config, obs_norm, action_norm)
    state = {k.removeprefix("network."): v for k, v in tensors.items()}
    try:
        policy.network.load_state_dict(state, strict=True)
    except RuntimeError as exc:
        raise CheckpointError(f"{weights}: weights do not match {config_file}: {exc}") from exc
    policy.network.eval()
    return policy, header

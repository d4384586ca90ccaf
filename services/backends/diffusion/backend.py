"""`DiffusionBackend`: a trained Diffusion Policy behind the PolicyBackend contract
(`agentic-exec serve --backend diffusion --option checkpoint=PATH`).

Per episode it keeps the observation vectors it was sent, by step, and conditions each sample
on the current one and those `obs_stride` steps earlier (before the episode's first, the
first), exactly as training windows are built (`train.WindowSampler`). The vectors come from
`agentic_exec.demos.demo_observation`, the function the demonstrations were recorded with.
Each `infer` samples a prediction with DDIM and returns its first `action_horizon` actions,
clipped to [-1, 1] (LIBERO's OSC_POSE delta range; gripper -1 open / +1 close).
"""

from __future__ import annotations

import threading
from collections import deque
from dataclasses import dataclass, field

import numpy as np

from agentic_exec.demos import PROPRIO_KEYS, demo_observation, observation_vector
from agentic_exec.observation import Observation
from agentic_exec.policy import BackendError, BackendMetadata, EpisodeTable, PolicyBackend

VERSION = "0.1.0"


@dataclass
class _Episode:
    generator: object
    history: deque = field(default_factory=deque)
    lock: threading.Lock = field(default_factory=threading.Lock)


class DiffusionBackend(PolicyBackend):
    """The `diffusion` backend.

    Options: `checkpoint` (a directory written by `train-policy diffusion`, or its
    model.safetensors), `inference_steps` (override the DDIM steps of the checkpoint),
    `threads` (torch CPU threads for this process; default: leave torch's setting). A missing or
    bad checkpoint raises BackendError naming it. Episodes are independent; each has its own lock.
    """

    def __init__(self, checkpoint: str = "", inference_steps: int | None = None, threads: int | None = None):
        import torch

        from services.backends.diffusion.policy import CheckpointError, load_policy

        if not checkpoint:
            raise BackendError("diffusion backend needs --option checkpoint=PATH (a train-policy output directory)")
        try:
            self.policy, header = load_policy(checkpoint)
        except CheckpointError as exc:
            raise BackendError(f"diffusion backend: {exc}") from None
        if threads is not None:
            if int(threads) < 1:
                raise BackendError(f"diffusion backend: threads must be >= 1, got {threads!r}")
            torch.set_num_threads(int(threads))
        config = self.policy.config
        if inference_steps is not None:
            if not 1 <= int(inference_steps) <= config.train_timesteps:
                raise BackendError(
                    f"diffusion backend: inference_steps must be 1-{config.train_timesteps}, got {inference_steps!r}"
                )
            config = config.replace(inference_steps=int(inference_steps))
            self.policy.config = config
        self.config = config
        self.checkpoint = str(checkpoint)
        self.task_id = (header.get("notes") or {}).get("task_id") or ""
        self._torch = torch
        self._episodes: EpisodeTable[_Episode] = EpisodeTable()
        self._keep = (config.obs_horizon - 1) * config.obs_stride + 2

    def metadata(self) -> BackendMetadata:
        c = self.config
        return BackendMetadata(
            backend="diffusion",
            version=VERSION,
            chunk_size=c.action_horizon,
            requires_privileged_state=any(k not in PROPRIO_KEYS for k in c.obs_keys),
            description=(
                "Diffusion Policy (Chi et al., RSS 2023; 1-D temporal U-Net with FiLM, DDIM sampling) on "
                "low-dimensional observations (proprioception and object poses), trained on demonstrations; "
                f"checkpoint {self.checkpoint}"
            ),
            settings={
                "checkpoint": self.checkpoint,
                "task_id": self.task_id,
                "chunk_size": str(c.action_horizon),
                "obs_keys": ",".join(c.obs_keys),
                "obs_dim": str(c.obs_dim),
                "obs_horizon": str(c.obs_horizon),
                "obs_stride": str(c.obs_stride),
                "pred_horizon": str(c.pred_horizon),
                "inference_steps": str(c.inference_steps),
            },
        )

    def reset(self, episode_id: str, task_id: str, seed: int = 0) -> None:
        """Start (or restart) an episode: its observation history is cleared and its sampling
        noise seeded from `seed`. A task other than the checkpoint's is refused."""
        if not episode_id:
            raise BackendError("diffusion backend: episode_id is empty")
        if self.task_id and task_id and task_id != self.task_id:
            raise BackendError(
                f"diffusion backend: checkpoint {self.checkpoint} was trained on {self.task_id}, not {task_id}"
            )
        generator = self._torch.Generator().manual_seed(int(seed) % (2**63))
        self._episodes.start(episode_id, task_id, _Episode(generator, deque(maxlen=self._keep)))

    def infer(self, obs: Observation) -> np.ndarray:
        try:
            episode = self._episodes.get(obs.episode_id, obs.task_id)
        except BackendError as error:
            raise BackendError(f"diffusion backend: {error}") from None
        try:
            vector = observation_vector(demo_observation(obs), self.config.obs_keys)
        except KeyError as error:
            hint = "" if obs.privileged else " (Observation.privileged is empty: the policy needs object poses)"
            raise BackendError(f"diffusion backend: {error.args[0]}{hint}") from None
        if vector.shape != (self.config.obs_dim,):
            raise BackendError(
                f"diffusion backend: observation has {vector.size} values, the policy takes {self.config.obs_dim}"
            )
        with episode.lock:
            history = episode.history
            if history and history[-1][0] == obs.step:  # the same step again (a retried call)
                history.pop()
            history.append((obs.step, vector))
            stacked = np.stack(self._window(history, obs.step))[None]
            actions = self.policy.sample(stacked, generator=episode.generator)[0]
        return np.clip(actions[: self.config.action_horizon], -1.0, 1.0).astype(np.float32)

    def _window(self, history: deque, step: int) -> list[np.ndarray]:
        """For k = obs_horizon - 1 ... 0: the latest vector at or before step - k * obs_stride,
        else the earliest kept (the episode's first)."""
        out = []
        for k in range(self.config.obs_horizon - 1, -1, -1):
            target = step - k * self.config.obs_stride
            chosen = history[0][1]
            for s, v in history:
                if s <= target:
                    chosen = v
            out.append(chosen)
        return out

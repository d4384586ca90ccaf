"""`lerobot`: a LeRobot pretrained policy directory (or hub id), loaded in this process.

Loading follows LeRobot's own evaluation: `PreTrainedConfig.from_pretrained(path)`, the policy
class for its `type` via `get_policy_class(...).from_pretrained(path, config=...)`, and the
saved pre/post-processor pipelines via `make_pre_post_processors(config, pretrained_path=path)`
(normalisation, tokenisation, device moves). Each `infer` builds the batch LeRobot's LIBERO env
produces (`lerobot_batch`): camera images as float32 [1, 3, H, W] in [0, 1] under the policy's
image feature keys (our frames are already turned 180 degrees, as LeRobot's LIBERO env turns
them), `observation.state` as the 8-D LIBERO state (eef position, axis-angle, finger
positions) and `task` as the instruction; the post-processed action is in LIBERO's convention.

Two ways to ask for actions (`chunk` option):
- `select_action` (default, as LeRobot's eval loop): the policy keeps its own action queue, so
  the instance follows one episode at a time: `reset` (and an `infer` for another episode than
  the last) calls `policy.reset()`; chunk_size is 1.
- `predict_action_chunk`: stateless; the first `n_action_steps` actions of each chunk are
  returned and our action queue executes them; chunk_size is n_action_steps.

LeRobot itself (with a CUDA torch) belongs on a GPU host: `pip install 'agentic-exec[lerobot]'`.
Its async inference server is NOT supported: it exchanges pickled objects (remote code execution).
"""

from __future__ import annotations

import logging
import threading
from collections.abc import Callable
from typing import Any

import numpy as np
from pydantic import Field

from agentic_exec.config import Config
from agentic_exec.contract import ACTION_DIM, BackendMetadata
from agentic_exec.observation import Observation
from agentic_exec.policy import BackendError, EpisodeTable, PolicyBackend
from services.adapters.state import LIBERO_STATE_DIM, libero_state

log = logging.getLogger(__name__)

#: LeRobot's LIBERO datasets: agentview under "image", wrist under "image2", 256 x 256.
DEFAULT_IMAGE_KEYS = {"observation.images.image": "agentview", "observation.images.image2": "wrist"}
RENDER_SIZE = 256
STATE_KEY = "observation.state"

#: (path, device) -> (policy, preprocessor, postprocessor)
Loader = Callable[[str, str], tuple[Any, Callable, Callable]]


class LeRobotSettings(Config):
    """Options of the `lerobot` backend (`--option KEY=VALUE`, or `lerobot:///PATH?KEY=VALUE`)."""

    path: str = Field(min_length=1)
    """Pretrained policy directory (config.json, model.safetensors, processor files) or hub id."""
    device: str = "auto"
    """torch device; auto: cuda when available, else cpu."""
    chunk: bool = False
    """Use predict_action_chunk (stateless, n_action_steps per call) instead of select_action."""
    image_keys: str | None = None
    """FEATURE:CAMERA pairs, e.g. observation.images.image:agentview,observation.images.image2:wrist; None: the
    policy's image features in LeRobot's LIBERO order."""
    name: str = Field(default="lerobot", min_length=1)
    """Backend name reported in metadata."""


def load_pretrained(path: str, device: str) -> tuple[Any, Callable, Callable]:
    """LeRobot's loading of a pretrained policy and its processors (module docstring)."""
    try:
        from lerobot.configs.policies import PreTrainedConfig
        from lerobot.policies.factory import get_policy_class, make_pre_post_processors
    except ImportError as exc:
        raise BackendError(
            f"the lerobot backend needs LeRobot ({exc}); on a GPU host: pip install 'agentic-exec[lerobot]'"
        ) from None
    config = PreTrainedConfig.from_pretrained(path)
    config.device = device
    policy = get_policy_class(config.type).from_pretrained(path, config=config)
    policy.eval()
    preprocessor, postprocessor = make_pre_post_processors(
        config, pretrained_path=path, preprocessor_overrides={"device_processor": {"device": device}}
    )
    return policy, preprocessor, postprocessor


def image_keys_of(config, option: str | None) -> dict[str, str]:
    """Policy image feature key -> our camera name, from the option or the policy's features."""
    if option:
        pairs = [entry.strip().rpartition(":") for entry in option.split(",") if entry.strip()]
        if any(not key or camera not in ("agentview", "wrist") for key, _, camera in pairs):
            raise BackendError(f"lerobot: image_keys {option!r} must be FEATURE:agentview|wrist pairs")
        return {key: camera for key, _, camera in pairs}
    features = [k for k in getattr(config, "input_features", {}) if k.startswith("observation.image")]
    if not features:
        raise BackendError("lerobot: the policy has no image input features; set image_keys")
    known = [k for k in DEFAULT_IMAGE_KEYS if k in features]
    if known:
        return {k: DEFAULT_IMAGE_KEYS[k] for k in known}
    if len(features) > 2:
        raise BackendError(f"lerobot: policy image features {features} are more than two cameras; set image_keys")
    return dict(zip(features, ("agentview", "wrist"), strict=False))


def lerobot_batch(obs: Observation, image_keys: dict[str, str]) -> dict[str, Any]:
    """The batch LeRobot's LIBERO env + `preprocess_observation` give a policy for `obs`."""
    import torch

    batch: dict[str, Any] = {}
    for key, camera in image_keys.items():
        if camera not in obs.images:
            raise BackendError(f"lerobot: observation lacks camera {camera!r} (for {key})")
        image = torch.from_numpy(np.ascontiguousarray(obs.images[camera])).permute(2, 0, 1)
        batch[key] = (image.to(torch.float32) / 255.0).unsqueeze(0)
    batch[STATE_KEY] = torch.from_numpy(libero_state(obs.state)).unsqueeze(0)
    batch["task"] = [str(obs.instruction)]
    return batch


def _numpy(action) -> np.ndarray:
    if hasattr(action, "detach"):
        action = action.detach().to("cpu").float().numpy()
    return np.asarray(action, dtype=np.float32)


class LeRobotBackend(PolicyBackend):
    """The `lerobot` backend. `loader` replaces `load_pretrained` (tests use a fake policy).

    Thread-safe: calls are serialised (one model, and in select mode one action queue)."""

    #: Not batched: the instance follows one episode at a time (its action queue and LeRobot's
    #: policy state are per episode), so calls go one by one (PolicyBackend.max_batch).
    max_batch = 1

    def __init__(self, loader: Loader | None = None, **options) -> None:
        self.settings = LeRobotSettings(**options)
        self.device = self.settings.device
        if self.device == "auto":
            import torch

            self.device = "cuda" if torch.cuda.is_available() else "cpu"
        loaded = (loader or load_pretrained)(self.settings.path, self.device)
        self.policy, self.preprocessor, self.postprocessor = loaded
        config = self.policy.config
        self.image_keys = image_keys_of(config, self.settings.image_keys)
        state = getattr(config, "input_features", {}).get(STATE_KEY)
        if state is not None and tuple(state.shape) != (LIBERO_STATE_DIM,):
            raise BackendError(f"lerobot: the policy expects a state of shape {tuple(state.shape)}; LIBERO's is (8,)")
        image = getattr(config, "input_features", {}).get(next(iter(self.image_keys)))
        self.render_size = tuple(image.shape[-2:]) if image is not None else (RENDER_SIZE, RENDER_SIZE)
        self.chunk_size = int(getattr(config, "n_action_steps", 1)) if self.settings.chunk else 1
        self._episodes: EpisodeTable[None] = EpisodeTable()
        self._current: str | None = None
        self._lock = threading.Lock()

    def metadata(self) -> BackendMetadata:
        kind = getattr(self.policy.config, "type", type(self.policy).__name__)
        mode = f"predict_action_chunk ({self.chunk_size} per call)" if self.settings.chunk else "select_action"
        return BackendMetadata(
            backend=self.settings.name,
            version=str(getattr(self.policy.config, "version", kind)),
            chunk_size=self.chunk_size,
            cameras=dict.fromkeys(self.image_keys.values(), self.render_size),
            description=f"LeRobot {kind} policy from {self.settings.path} on {self.device}, {mode}",
            settings={"path": self.settings.path, "device": self.device, "chunk": str(self.settings.chunk).lower()},
        )

    def reset(self, episode_id: str, task_id: str, seed: int = 0) -> None:
        self._episodes.start(episode_id, task_id)
        with self._lock:
            self._switch(episode_id, force=True)

    def infer(self, obs: Observation) -> np.ndarray:
        self._episodes.get(obs.episode_id, obs.task_id)
        import torch

        batch = lerobot_batch(obs, self.image_keys)
        with self._lock, torch.inference_mode():
            self._switch(obs.episode_id)
            batch = self.preprocessor(batch)
            if self.settings.chunk:
                actions = _numpy(self.postprocessor(self.policy.predict_action_chunk(batch)))
                actions = actions.reshape(-1, actions.shape[-1])[: self.chunk_size]
            else:
                actions = _numpy(self.postprocessor(self.policy.select_action(batch))).reshape(1, -1)
        if actions.shape != (self.chunk_size, ACTION_DIM) or not np.all(np.isfinite(actions)):
            raise BackendError(f"lerobot: the policy returned actions of shape {actions.shape}, expected 7 finite")
        return actions

    def _switch(self, episode_id: str, force: bool = False) -> None:
        """Clear the policy's queues when a different episode (or a restart) begins."""
        if force or episode_id != self._current:
            if self._current is not None and not force:
                log.warning("lerobot: episode %r interleaved with %r; policy queue reset", episode_id, self._current)
            self.policy.reset()
            self._current = episode_id

"""`DiffusionBackend`: a trained Diffusion Policy behind the PolicyBackend contract
(`agentic-exec serve --backend diffusion --option checkpoint=PATH`).

Per episode it keeps the observation vectors it was sent, by step, and conditions each sample
on the current one and those `obs_stride` steps earlier (before the episode's first, the
first), exactly as training windows are built (`train.WindowSampler`). The vectors come from
`agentic_exec.demos.demo_observation`, the function the demonstrations were recorded with.
Each `infer` samples a prediction with DDIM and returns its first `action_horizon` actions,
clipped to [-1, 1] (LIBERO's OSC_POSE delta range; gripper -1 open / +1 close).

`infer_batch` runs one denoising loop over a batch of episodes (per task of a library). Each
episode draws its noise from its own generator, seeded at reset, and (option `batch_invariant`)
the network runs in batch-invariant mode (network.py) on one CPU thread, so an
episode's actions are bit-identical alone and in any batch: who shares the batch changes
nothing. One thread because a multi-threaded matrix product splits its work by size, which
moves the last bits again. `infer` is the same computation for one episode.
"""

from __future__ import annotations

import contextlib
import hashlib
import threading
from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from agentic_exec.demos import PROPRIO_KEYS, demo_observation, observation_vector
from agentic_exec.observation import Observation
from agentic_exec.policy import BackendError, BackendMetadata, EpisodeTable, PolicyBackend

VERSION = "0.1.0"


@dataclass
class _Task:
    """One task's policy, loaded from `checkpoint`."""

    policy: object
    checkpoint: str

    @property
    def config(self):
        return self.policy.config

    @property
    def keep(self) -> int:
        """Observations an episode must keep for its windows."""
        return (self.config.obs_horizon - 1) * self.config.obs_stride + 2


@dataclass
class _Episode:
    task: _Task
    generator: object
    history: deque = field(default_factory=deque)
    lock: threading.Lock = field(default_factory=threading.Lock)
    #: For a task-conditioned policy: the episode's task index, and the keys its task lacks (zeros).
    task_index: int | None = None
    zeros: dict = field(default_factory=dict)


def checkpoint_dirs(path: Path) -> list[Path]:
    """The checkpoints `path` names: itself (a checkpoint directory or its model.safetensors),
    or, for a policy library, every subdirectory that holds a config.json."""
    from services.backends.diffusion.policy import CONFIG_FILE

    if path.is_file() or (path / CONFIG_FILE).is_file() or not path.is_dir():
        return [path]
    return sorted(d for d in path.iterdir() if (d / CONFIG_FILE).is_file())


def weights_digest(dirs: Sequence[Path], inference_steps: int | None = None) -> str:
    """sha256 over the weight files of `dirs` in order (and an inference_steps override): which
    trained policy this is, whatever its path. The supervisor keys reference libraries on it
    (BackendMetadata.policy_name), so two checkpoints never share one."""
    from services.backends.diffusion.policy import WEIGHTS_FILE

    digest = hashlib.sha256()
    for d in dirs:
        path = d if d.is_file() else d / WEIGHTS_FILE
        digest.update(hashlib.sha256(path.read_bytes()).digest())
    if inference_steps is not None:
        digest.update(f"inference_steps={int(inference_steps)}".encode())
    return digest.hexdigest()


class DiffusionBackend(PolicyBackend):
    """The `diffusion` backend.

    Options: `checkpoint` (a directory written by `train-policy diffusion`, or its
    model.safetensors; or a *policy library*, a directory of such directories, one per task,
    each serving the task its config names; a task-conditioned checkpoint serves every task it
    was trained on, alone or in a library), `inference_steps` (override the DDIM steps of the
    checkpoints), `threads` (torch CPU threads for this process; default: leave torch's
    setting; with `batch_invariant` the network itself runs on one). `batch_invariant` (default
    false): true runs the network batch-invariant on one thread, so an episode's actions do not
    depend on its batch (module docstring), and offers batching (`max_batch` 8, the batch the
    action server gathers for `--max-batch 0`); false: the library's kernels on `threads`
    threads, concurrent calls, no batching unless the server is told to (`--max-batch N`, and an
    episode's actions then move in the last bits with its batch). Measured on a 2-core CPU, the
    library's kernels unbatched were the faster (docs/deployment.md#batched-inference). A missing
    or bad checkpoint raises BackendError naming it. Episodes are independent; each has its own
    lock.
    """

    def __init__(
        self,
        checkpoint: str = "",
        inference_steps: int | None = None,
        threads: int | None = None,
        batch_invariant: bool = False,
    ):
        import torch

        if not checkpoint:
            raise BackendError("diffusion backend needs --option checkpoint=PATH (a train-policy output directory)")
        if threads is not None:
            if int(threads) < 1:
                raise BackendError(f"diffusion backend: threads must be >= 1, got {threads!r}")
            torch.set_num_threads(int(threads))
        self.checkpoint = str(checkpoint)
        dirs = checkpoint_dirs(Path(checkpoint))
        if not dirs:
            raise BackendError(
                f"diffusion backend: {checkpoint} holds neither a checkpoint nor checkpoint directories "
                "(each with config.json and model.safetensors)"
            )
        loaded = [entry for d in dirs for entry in _load(d, inference_steps)]
        self.weights = weights_digest(dirs, inference_steps)
        self.batch_invariant = bool(batch_invariant)
        self.max_batch = 8 if self.batch_invariant else 1
        for task in {id(t): t for _, t in loaded}.values():
            task.policy.network.set_batch_invariant(self.batch_invariant)
        self._torch = torch
        self._episodes: EpisodeTable[_Episode] = EpisodeTable()
        if len(loaded) == 1:
            self._single: _Task | None = loaded[0][1]
            self.task_id = loaded[0][0]
            self.tasks = {self.task_id: self._single} if self.task_id else {}
        else:
            self._single, self.task_id = None, ""
            self.tasks = _library(loaded, self.checkpoint)

    @property
    def policy(self):
        """The policy of a single checkpoint (None for a library: see `tasks`)."""
        return self._single.policy if self._single else None

    @property
    def config(self):
        """The settings of a single checkpoint, or a library's first (they share the chunk size)."""
        return (self._single or next(iter(self.tasks.values()))).config

    def metadata(self) -> BackendMetadata:
        c = self.config
        policies = [self._single] if self._single else list(self.tasks.values())
        settings = {"checkpoint": self.checkpoint, "weights": self.weights, "chunk_size": str(c.action_horizon)}
        settings["batch_invariant"] = str(self.batch_invariant).lower()
        if self._single:
            settings.update(
                task_id=self.task_id,
                obs_keys=",".join(c.obs_keys),
                obs_dim=str(c.obs_dim),
                obs_horizon=str(c.obs_horizon),
                obs_stride=str(c.obs_stride),
                pred_horizon=str(c.pred_horizon),
                inference_steps=str(c.inference_steps),
            )
        else:
            settings["tasks"] = ",".join(self.tasks)
            for task_id, task in self.tasks.items():
                settings[f"obs_keys[{task_id}]"] = ",".join(task.config.obs_keys)
        return BackendMetadata(
            backend="diffusion",
            version=VERSION,
            chunk_size=c.action_horizon,
            requires_privileged_state=any(k not in PROPRIO_KEYS for p in policies for k in p.config.obs_keys),
            description=(
                "Diffusion Policy (Chi et al., RSS 2023; 1-D temporal U-Net with FiLM, DDIM sampling) on "
                "low-dimensional observations (proprioception and object poses), trained on demonstrations; "
                + (
                    f"checkpoint {self.checkpoint}"
                    if self._single
                    else f"library {self.checkpoint}, tasks " + ", ".join(self.tasks)
                )
            ),
            settings=settings,
        )

    def reset(self, episode_id: str, task_id: str, seed: int = 0) -> None:
        """Start (or restart) an episode: its observation history is cleared and its sampling
        noise seeded from `seed`. A task the checkpoint (or library) was not trained on is refused."""
        if not episode_id:
            raise BackendError("diffusion backend: episode_id is empty")
        if self._single is not None:
            if self.task_id and task_id and task_id != self.task_id:
                raise BackendError(
                    f"diffusion backend: checkpoint {self.checkpoint} was trained on {self.task_id}, not {task_id}"
                )
            task = self._single
        elif task_id in self.tasks:
            task = self.tasks[task_id]
        else:
            raise BackendError(
                f"diffusion backend: library {self.checkpoint} has no policy for {task_id!r} "
                f"(it has {', '.join(self.tasks)})"
            )
        generator = self._torch.Generator().manual_seed(int(seed) % (2**63))
        episode = _Episode(task, generator, deque(maxlen=task.keep))
        config = task.config
        if config.tasks:
            episode.task_index = config.tasks.index(task_id)
            episode.zeros = config.zero_keys(task_id)
        self._episodes.start(episode_id, task_id, episode)

    def infer(self, obs: Observation) -> np.ndarray:
        episode, vector = self._prepare(obs)
        return self._sample(episode.task, [(episode, obs.step, vector)])[0]

    def infer_batch(self, observations: Sequence[Observation]) -> list[np.ndarray | Exception]:
        """One denoising loop per task over its episodes (module docstring); a refused
        observation (unknown episode, wrong size) is its own BackendError. An episode given twice
        is answered in order, its later step in a later loop."""
        results: list[np.ndarray | Exception | None] = [None] * len(observations)
        pending = []
        for i, obs in enumerate(observations):
            try:
                pending.append((i, obs.step, *self._prepare(obs)))
            except BackendError as exc:
                results[i] = exc
        while pending:
            rounds: dict[int, list] = {}  # id(task) -> this loop's (index, step, episode, vector)
            seen, later = set(), []
            for item in pending:
                episode = item[2]
                (later if id(episode) in seen else rounds.setdefault(id(episode.task), [])).append(item)
                seen.add(id(episode))
            for items in rounds.values():
                chunks = self._sample(items[0][2].task, [(episode, step, vector) for _, step, episode, vector in items])
                for (i, *_), chunk in zip(items, chunks, strict=True):
                    results[i] = chunk
            pending = later
        return results

    def _prepare(self, obs: Observation) -> tuple[_Episode, np.ndarray]:
        """The observation's episode and observation vector; BackendError for a refused one."""
        try:
            episode = self._episodes.get(obs.episode_id, obs.task_id)
        except BackendError as error:
            raise BackendError(f"diffusion backend: {error}") from None
        config = episode.task.config
        try:
            features = demo_observation(obs)
            for key, size in episode.zeros.items():  # what the policy saw of this task's scene in training
                features[key] = np.zeros(size, np.float32)
            vector = observation_vector(features, config.obs_keys)
        except KeyError as error:
            hint = "" if obs.privileged else " (Observation.privileged is empty: the policy needs object poses)"
            raise BackendError(f"diffusion backend: {error.args[0]}{hint}") from None
        if vector.shape != (config.obs_dim,):
            raise BackendError(
                f"diffusion backend: observation has {vector.size} values, the policy takes {config.obs_dim}"
            )
        return episode, vector

    def _sample(self, task: _Task, items: list[tuple[_Episode, int, np.ndarray]]) -> list[np.ndarray]:
        """Chunks for distinct episodes of one task, each at (step, observation vector), from
        one batched sample; each episode's history and noise stream advance under its lock."""
        config = task.config
        with contextlib.ExitStack() as locks:
            # In one order everywhere, so two callers sharing episodes cannot deadlock.
            for episode, _, _ in sorted(items, key=lambda item: id(item[0])):
                locks.enter_context(episode.lock)
            windows = []
            for episode, step, vector in items:
                history = episode.history
                if history and history[-1][0] == step:  # the same step again (a retried call)
                    history.pop()
                history.append((step, vector))
                windows.append(np.stack(_window(config, history, step)))
            generators = [episode.generator for episode, _, _ in items]
            tasks = [episode.task_index for episode, _, _ in items] if config.tasks else None
            with _one_thread(self._torch) if self.batch_invariant else contextlib.nullcontext():
                actions = task.policy.sample(np.stack(windows), generator=generators, task=tasks)
        return [np.clip(a[: config.action_horizon], -1.0, 1.0).astype(np.float32) for a in actions]


_ONE_THREAD = threading.Lock()


@contextlib.contextmanager
def _one_thread(torch):
    """torch on one intra-op thread for the block (restored after). Process-wide, so the blocks
    of all backends in the process take turns."""
    with _ONE_THREAD:
        before = torch.get_num_threads()
        torch.set_num_threads(1)
        try:
            yield
        finally:
            torch.set_num_threads(before)


def _load(directory: Path, inference_steps: int | None) -> list[tuple[str, _Task]]:
    """[(task_id or "", the task's policy)] of one checkpoint, one entry per task of a
    task-conditioned one (all sharing its policy); BackendError when it cannot load."""
    from services.backends.diffusion.policy import CheckpointError, load_policy

    try:
        policy, header = load_policy(directory)
    except CheckpointError as exc:
        raise BackendError(f"diffusion backend: {exc}") from None
    if inference_steps is not None:
        limit = policy.config.train_timesteps
        if not 1 <= int(inference_steps) <= limit:
            raise BackendError(f"diffusion backend: inference_steps must be 1-{limit}, got {inference_steps!r}")
        policy.config = policy.config.replace(inference_steps=int(inference_steps))
    task = _Task(policy, str(directory))
    if policy.config.tasks:
        return [(task_id, task) for task_id in policy.config.tasks]
    return [((header.get("notes") or {}).get("task_id") or "", task)]


def _library(loaded: list[tuple[str, _Task]], root: str) -> dict[str, _Task]:
    """task_id -> policy of a library's checkpoints; BackendError when one names no task, two
    name the same task, or their chunk sizes differ (the metadata has one)."""
    tasks: dict[str, _Task] = {}
    for task_id, task in loaded:
        if not task_id:
            raise BackendError(f"diffusion backend: {task.checkpoint} in library {root} names no task_id in its notes")
        if task_id in tasks:
            raise BackendError(
                f"diffusion backend: library {root} has two policies for {task_id}: "
                f"{tasks[task_id].checkpoint} and {task.checkpoint}"
            )
        tasks[task_id] = task
    horizons = {t.config.action_horizon for t in tasks.values()}
    if len(horizons) > 1:
        raise BackendError(f"diffusion backend: library {root} mixes action horizons {sorted(horizons)}")
    return tasks


def _window(config, history: deque, step: int) -> list[np.ndarray]:
    """For k = obs_horizon - 1 ... 0: the latest vector at or before step - k * obs_stride,
    else the earliest kept (the episode's first)."""
    out = []
    for k in range(config.obs_horizon - 1, -1, -1):
        target = step - k * config.obs_stride
        chosen = history[0][1]
        for s, v in history:
            if s <= target:
                chosen = v
        out.append(chosen)
    return out

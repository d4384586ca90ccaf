"""The learner: PPO updates of the actor-critic from accepted episodes, policy versions,
checkpoints, and the TensorBoard logs (charts/, losses/, lag/).

It owns the network, the optimiser and the counters; the service (`service.py`) feeds it
episodes and publishes what it produces. Pure Python and torch, no gRPC.
"""

from __future__ import annotations

import json
import logging
import time
from pathlib import Path

import numpy as np
import torch

from agentic_exec.contract import ExecutionMode
from agentic_exec.method import ppo
from agentic_exec.method.network import ActorCritic, CheckpointMeta, save_checkpoint
from trainer import checkpoint
from trainer.intake import Episode
from trainer.settings import TrainerSettings

log = logging.getLogger(__name__)

#: One JSON line per update, in the checkpoint directory (what training_curve.png is drawn from).
METRICS_FILE = "metrics.jsonl"


class Learner:
    """Starts fresh (generation 1, version 0) or from the newest checkpoint in
    settings.checkpoint_dir (generation + 1, the same version and counters)."""

    def __init__(self, settings: TrainerSettings):
        self.settings = settings
        self.cfg = settings.ppo_config()
        self.rewards = settings.reward_config()
        self.torch_rng = torch.Generator().manual_seed(settings.seed)
        existing = checkpoint.checkpoints(settings.checkpoint_dir)
        if existing:
            network, meta, optimizer, state, rng = checkpoint.load(existing[-1], self.cfg.optimizer)
            wanted = settings.network_config()
            if network.config.privileged_dim != wanted.privileged_dim:
                raise ValueError(
                    f"checkpoint {existing[-1]} has a critic input of {network.config.privileged_dim}, the settings "
                    f"ask for {wanted.privileged_dim} (--privileged-dim): resume with its size or start on a fresh "
                    "--checkpoint-dir"
                )
            if network.config != wanted:
                raise ValueError(f"checkpoint {existing[-1]} has network {network.config}, settings ask for {wanted}")
            self.torch_rng.set_state(rng)
            state.generation += 1
            self.resumed_from: Path | None = existing[-1]
        else:
            network = ActorCritic(settings.network_config(), seed=settings.seed)
            ppo.apply_mode_prior(network, self.cfg.initial_mode_probs)
            optimizer = self.cfg.optimizer(network)
            state = checkpoint.TrainerState(generation=1)
            self.resumed_from = None
        self.network, self.optimizer, self.state = network, optimizer, state
        self.np_rng = np.random.default_rng(settings.seed)
        if state.numpy_rng:
            self.np_rng.bit_generator.state = state.numpy_rng
        self.writer = None
        if settings.log_dir is not None:
            from torch.utils.tensorboard import SummaryWriter

            self.writer = SummaryWriter(str(settings.log_dir))
        self._t0 = time.perf_counter() - state.wall_s
        self._last_update: float | None = None  # end of the previous update, for decisions per second

    @property
    def version(self) -> int:
        return self.state.version

    @property
    def generation(self) -> int:
        return self.state.generation

    def meta(self) -> CheckpointMeta:
        return CheckpointMeta(
            network=self.network.config,
            policy_version=self.state.version,
            generation=self.state.generation,
            decision_interval=self.settings.decision_interval,
            history_length=self.settings.history_length,
            notes={"task_id": self.settings.task_id, "decisions": self.state.decisions, "seed": self.settings.seed},
        )

    def policy_bytes(self, scratch: Path) -> bytes:
        """The current policy as the safetensors file a supervisor loads."""
        path = save_checkpoint(self.network, self.meta(), scratch / f"publish-{self.state.version}.safetensors")
        data = path.read_bytes()
        path.unlink()
        return data

    def update(self, episodes: list[Episode], lag: list[int]) -> dict[str, float]:
        """One PPO update on `episodes`; bumps the version and writes a checkpoint. Returns metrics."""
        t0 = time.perf_counter()
        batch_episodes = []
        for e in episodes:  # the intake gave each episode its outcome (rewards.episode_outcome)
            batch_episodes.append(
                ppo.Episode(
                    obs=e.obs,
                    modes=e.modes,
                    log_probs=e.log_probs,
                    outcome=e.outcome,
                    privileged=e.privileged if self.network.config.privileged_dim else None,
                    final_obs=e.final_obs,
                    final_privileged=e.final_privileged if self.network.config.privileged_dim else None,
                )
            )
        # Before the update (docs/training.md, Input normaliser): PPO's clipping then covers the
        # whole change from the policy that collected the batch to the one published, statistics
        # shift included.
        self.network.update_normalizer(
            np.concatenate([e.obs for e in episodes]),
            np.concatenate([e.privileged for e in episodes]) if self.network.config.privileged_dim else None,
        )
        batch = ppo.make_batch(batch_episodes, self.network, self.rewards, self.cfg)
        diagnostics = ppo.batch_diagnostics(
            self.network, batch, [e.outcome for e in batch_episodes], torch.Generator().manual_seed(self.state.updates)
        )
        metrics = ppo.ppo_update(self.network, self.optimizer, batch, self.cfg, self.torch_rng)
        n = len(batch)
        self.state.version += 1
        self.state.updates += 1
        self.state.decisions += n
        self.state.episodes += len(episodes)
        modes = np.concatenate([e.modes for e in episodes])
        metrics.update(diagnostics)
        metrics.update(
            {
                "charts/success_rate": float(np.mean([e.success for e in episodes])),
                "charts/episode_length": float(np.mean([e.steps for e in episodes])),
                "charts/episode_return": float(np.mean([e.rewards.sum() for e in episodes])),
                "charts/recovery_steps": float(np.mean([e.recovery_steps for e in episodes])),
                "charts/decisions_per_s": 0.0
                if self._last_update is None
                else n / max(time.perf_counter() - self._last_update, 1e-9),
                "charts/update_s": time.perf_counter() - t0,
                "lag/version_lag": float(np.mean(lag)) if lag else 0.0,
            }
        )
        for mode in ExecutionMode:
            metrics[f"charts/decisions_{mode.name.lower()}"] = float(np.mean(modes == mode))
        self._last_update = time.perf_counter()
        return metrics

    def log(self, metrics: dict[str, float], dropped: dict[str, int]) -> None:
        """TensorBoard scalars (when log_dir is set) and one line of checkpoint_dir/metrics.jsonl."""
        step = self.state.decisions
        row = {"decisions": step, "version": self.state.version, "generation": self.state.generation}
        row.update({k: v for k, v in metrics.items() if v is not None and np.isfinite(v)})
        row.update({f"lag/dropped_{k}": v for k, v in dropped.items()})
        with (self.settings.checkpoint_dir / METRICS_FILE).open("a") as f:
            f.write(json.dumps(row) + "\n")
        if self.writer is None:
            return
        for key, value in metrics.items():
            if value is not None and np.isfinite(value):
                self.writer.add_scalar(key, value, step)
        for reason, count in dropped.items():
            self.writer.add_scalar(f"lag/dropped_{reason}", count, step)
        self.writer.flush()

    def save(self, dropped: dict[str, int], consumed: dict[str, int]) -> Path:
        self.state.dropped, self.state.consumed = dict(dropped), dict(consumed)
        self.state.numpy_rng = self.np_rng.bit_generator.state
        self.state.wall_s = time.perf_counter() - self._t0
        return checkpoint.save(
            self.settings.checkpoint_dir,
            self.network,
            self.meta(),
            self.optimizer,
            self.state,
            self.torch_rng,
            keep=self.settings.keep_checkpoints,
        )

    def close(self) -> None:
        if self.writer is not None:
            self.writer.close()

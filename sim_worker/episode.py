"""One LIBERO episode driven by an action source, and the record it leaves behind."""

from __future__ import annotations

import json
import time
import zlib
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from sim_worker.disturbance import DisturbanceConfig, DisturbanceSchedule
from sim_worker.env import LiberoEnv
from sim_worker.policy import ActionQueue, ActionSource


@dataclass(frozen=True)
class EpisodeSpec:
    """Which episode to run: task, initial state, seed."""

    suite: str
    task_index: int
    init_state: int
    seed: int

    @property
    def task_id(self) -> str:
        return f"{self.suite}/{self.task_index}"

    @property
    def episode_id(self) -> str:
        return f"{self.suite}/{self.task_index}/{self.init_state}/{self.seed}"


def episode_seed(base_seed: int, suite: str, task_index: int, episode: int) -> int:
    """A stable per-episode seed, independent of which worker runs the episode."""
    return zlib.crc32(f"{base_seed}/{suite}/{task_index}/{episode}".encode())


@dataclass
class EpisodeRecord:
    """What happened in one episode. Arrays are per control step after settling."""

    spec: EpisodeSpec
    success: bool
    steps: int
    disturbed_at: int | None
    actions: np.ndarray  # [T, 7] executed (after disturbance)
    policy_actions: np.ndarray  # [T, 7] as the policy gave them
    proprio: np.ndarray  # [T + 1, 16] state before each step, and the last one
    contact: np.ndarray  # [T] bool, force >= threshold after the step
    contact_force: np.ndarray  # [T] newtons, bias removed
    timings: dict[str, float] = field(default_factory=dict)

    def summary(self) -> dict:
        """JSON-able one-line description (no arrays)."""
        return {
            **asdict(self.spec),
            "task_id": self.spec.task_id,
            "episode_id": self.spec.episode_id,
            "success": self.success,
            "steps": self.steps,
            "disturbed_at": self.disturbed_at,
            "timings": {k: round(v, 4) for k, v in self.timings.items()},
        }

    def save(self, directory: Path) -> Path:
        """Write arrays and summary to `<directory>/<suite>_t<task>_i<init>_s<seed>.npz`."""
        directory.mkdir(parents=True, exist_ok=True)
        s = self.spec
        path = directory / f"{s.suite}_t{s.task_index:02d}_i{s.init_state:02d}_s{s.seed}.npz"
        np.savez_compressed(
            path,
            actions=self.actions,
            policy_actions=self.policy_actions,
            proprio=self.proprio,
            contact=self.contact,
            contact_force=self.contact_force,
            success=np.bool_(self.success),
            disturbed_at=np.int64(-1 if self.disturbed_at is None else self.disturbed_at),
            summary=np.array(json.dumps(self.summary())),
        )
        return path


def run_episode(
    env: LiberoEnv, source: ActionSource, spec: EpisodeSpec, disturbance: DisturbanceConfig
) -> EpisodeRecord:
    """Run one episode to success or the step budget. Recovery is not part of this loop."""
    t_start = time.perf_counter()
    obs, info = env.reset(seed=spec.seed, options={"init_state": spec.init_state, "episode_id": spec.episode_id})
    source.reset(spec.episode_id, spec.task_id, spec.seed)
    schedule = DisturbanceSchedule(disturbance, env.cfg.max_steps, spec.seed)
    queue = ActionQueue(source)
    t_loop = time.perf_counter()
    actions, policy_actions, proprio, contact, force = [], [], [obs.state], [], []
    env_ms = 0.0
    success = False
    while True:
        policy_action = queue.next(obs)
        action, _ = schedule.apply(env.step_count, policy_action)
        t0 = time.perf_counter()
        obs, _, terminated, truncated, info = env.step(action)
        env_ms += (time.perf_counter() - t0) * 1e3
        actions.append(action)
        policy_actions.append(policy_action)
        proprio.append(obs.state)
        contact.append(info["contact"])
        force.append(info["contact_force"])
        if terminated or truncated:
            success = bool(info["success"])
            break
    steps = len(actions)
    infer = np.array(queue.infer_ms or [0.0])
    timings = {
        "reset_s": env.timings["reset_s"],
        "settle_s": env.timings["settle_s"],
        "wall_s": time.perf_counter() - t_start,
        "loop_s": time.perf_counter() - t_loop,
        "env_step_ms": env_ms / max(steps, 1),
        "infer_ms_p50": float(np.percentile(infer, 50)),
        "infer_ms_p99": float(np.percentile(infer, 99)),
        "infer_calls": float(len(queue.infer_ms)),
    }
    return EpisodeRecord(
        spec=spec,
        success=success,
        steps=steps,
        disturbed_at=schedule.start if schedule.start is not None and schedule.start < steps else None,
        actions=np.asarray(actions, dtype=np.float32),
        policy_actions=np.asarray(policy_actions, dtype=np.float32),
        proprio=np.asarray(proprio, dtype=np.float32),
        contact=np.asarray(contact, dtype=bool),
        contact_force=np.asarray(force, dtype=np.float32),
        timings=timings,
    )

"""A gymnasium-style LIBERO environment that speaks the project's Observation.

`reset()` restores one of the benchmark's fixed initial states with a soft reset
(`hard_reset=False` + `set_init_state`, tens of milliseconds instead of seconds) that leaves
nothing of earlier episodes behind (`sim_worker.soft_reset`) and runs the settle steps; `step()`
returns `(obs, reward, terminated, truncated, info)`. Cameras are rendered only when asked for,
so the CPU default path is state based.
"""

from __future__ import annotations

import logging
import os
import time
from typing import Any

import gymnasium as gym
import numpy as np
from pydantic import Field

from agentic_exec.config import Config
from agentic_exec.observation import Observation
from agentic_exec.suites import SETTLE_STEPS, STEP_BUDGETS, TaskSelectionError, init_states, task_info
from sim_worker import speedups
from sim_worker.contact import DEFAULT_THRESHOLD_N, ContactSensor
from sim_worker.soft_reset import soft_reset

log = logging.getLogger(__name__)

# robosuite warns at import that it has no private macro file (we need none) and copies every
# warning to the root logger; keep its errors only.
_robosuite_log = logging.getLogger("robosuite_logs")
_robosuite_log.setLevel(logging.ERROR)
_robosuite_log.propagate = False

#: Our camera names -> robosuite camera names.
CAMERAS = {"agentview": "agentview", "wrist": "robot0_eye_in_hand"}
NOOP_ACTION = np.array([0, 0, 0, 0, 0, 0, -1], dtype=np.float32)


class LiberoEnvConfig(Config):
    """Which task to run and what to observe. `LiberoEnvConfig(suite, task_index, **options)`."""

    suite: str
    """LIBERO suite."""
    task_index: int
    """Task index within the suite."""
    cameras: dict[str, tuple[int, int]] = Field(default_factory=dict)
    """Camera name ("agentview", "wrist") -> (height, width); empty = state only."""
    privileged: bool = False
    """Put privileged simulator state (object poses) into each Observation."""
    settle_steps: int = SETTLE_STEPS
    """No-op steps after a reset, before the episode starts."""
    max_steps: int = None  # type: ignore[assignment]  # filled in by _budget
    """Control steps after settling before truncation; default the suite's budget."""
    contact_threshold_n: float = DEFAULT_THRESHOLD_N
    """Contact-flag threshold on the wrist force, newtons (resting bias removed)."""
    speedups: bool = True
    """Bit-identical faster stepping (`sim_worker/speedups.py`), state-only envs only. Resolved on
    construction: False when the environment variable AGENTIC_EXEC_SPEEDUPS=0 is set."""

    def __init__(self, suite: str | None = None, task_index: int | None = None, /, **data: Any):
        if suite is not None:
            data["suite"] = suite
        if task_index is not None:
            data["task_index"] = task_index
        # TaskSelectionError, not a ValidationError: callers tell a bad selection from bad settings
        if data.get("suite") not in STEP_BUDGETS:
            raise TaskSelectionError(f"unknown suite {data.get('suite')!r}; choose one of {', '.join(STEP_BUDGETS)}")
        if data.get("max_steps") is None:
            data["max_steps"] = STEP_BUDGETS[data["suite"]]
        data["speedups"] = bool(data.get("speedups", True)) and speedups.enabled_by_environment()
        super().__init__(**data)

    @classmethod
    def for_policy(cls, meta, suite: str, task_index: int, /, **data: Any) -> LiberoEnvConfig:
        """The env a policy with metadata `meta` (`agentic_exec.policy.PolicyMetadata`) needs: its
        cameras on top of `data`'s, and the privileged state when it reads it."""
        cameras = {**data.pop("cameras", {}), **meta.cameras}
        return cls(suite, task_index, cameras=cameras, privileged=meta.requires_privileged_state, **data)

    def check(self) -> list[str]:
        problems = []
        unknown = set(self.cameras) - set(CAMERAS)
        if unknown:
            problems.append(f"unknown cameras {sorted(unknown)}; available: {sorted(CAMERAS)}")
        sizes = {tuple(v) for v in self.cameras.values()}
        if len(sizes) > 1:
            problems.append(f"all cameras must share one size (robosuite renders them alike); got {sorted(sizes)}")
        if self.max_steps <= 0 or self.settle_steps < 0:
            problems.append("max_steps must be > 0 and settle_steps >= 0")
        return problems


class LiberoEnv(gym.Env):
    """One LIBERO task. Observations are `agentic_exec.observation.Observation` objects."""

    metadata = {"render_modes": []}
    action_space = gym.spaces.Box(-1.0, 1.0, shape=(7,), dtype=np.float32)

    def __init__(self, cfg: LiberoEnvConfig):
        self.cfg = cfg
        self.task = task_info(cfg.suite, cfg.task_index)
        self._init_states = init_states(cfg.suite, cfg.task_index)
        t0 = time.perf_counter()
        self._env = _make_env(self.task.bddl_file, cfg.cameras)
        self.timings = {"construct_s": time.perf_counter() - t0}
        self.raw = self._env.env
        #: Whether this env steps with the speed-ups (False: robosuite's stock step).
        self.speedups_active = False
        if cfg.speedups and cfg.cameras:
            log.info("speed-ups cover state-only envs; this env renders cameras and keeps the stock step")
        elif cfg.speedups:
            self.speedups_active = speedups.apply(self.raw)
        self.contact = ContactSensor(self.raw, cfg.contact_threshold_n)
        from sim_worker.oracle import FactTracker

        #: Privileged facts of the current episode (oracle supervisor, failure classification).
        self.facts = FactTracker(self.task.task_id)
        from sim_worker.critic import task_goal

        self._goal = task_goal(self.task.task_id)
        self._start: dict[str, np.ndarray] = {}
        self._privileged_fn = None
        if cfg.privileged:
            from sim_worker.privileged import privileged_state

            self._privileged_fn = privileged_state
        self.episode_id = ""
        self.step_count = 0
        self.init_state_index = 0
        self._own_posture: np.ndarray | None = None

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        """Restore an initial state and settle. options: init_state (int), episode_id (str),
        placement_jitter (metres: shift the movable objects, `sim_worker.placement`, drawn from `seed`)."""
        super().reset(seed=seed)
        options = options or {}
        index = int(options.get("init_state", 0))
        if not 0 <= index < len(self._init_states):
            raise TaskSelectionError(
                f"{self.task.task_id} has initial states 0-{len(self._init_states) - 1}; got {index}"
            )
        self.init_state_index = index
        self.episode_id = str(options.get("episode_id", f"{self.task.task_id}/{index}"))
        t0 = time.perf_counter()
        raw_obs = soft_reset(self._env, self.task.task_id, index, self._init_states[index])
        self._own_posture = None  # the reset built a new controller with its own posture
        jitter = float(options.get("placement_jitter", 0.0))
        if jitter > 0:
            from sim_worker.placement import shift_objects

            shift_objects(self.raw, np.random.default_rng([0 if seed is None else seed, 3]), jitter)
            raw_obs = self.raw._get_observations(force_update=True)
        reset_s = time.perf_counter() - t0
        self.contact.begin_calibration()
        for _ in range(self.cfg.settle_steps):
            raw_obs, _, _, _ = self._env.step(NOOP_ACTION)
            self.contact.sample_bias()
        self.contact.end_calibration()
        self.facts.reset(self.raw)
        from sim_worker.critic import start_poses
        from sim_worker.privileged import privileged_state

        self._start = start_poses(privileged_state(self.raw))
        self.step_count = 0
        self.timings.update(reset_s=reset_s, settle_s=time.perf_counter() - t0 - reset_s)
        self._raw_obs = raw_obs
        return self._observation(raw_obs), {"contact": False, "contact_force": 0.0, "success": False}

    def step(self, action):
        action = np.asarray(action, dtype=np.float64)
        if action.shape != (7,) or not np.all(np.isfinite(action)):
            raise ValueError(f"action must be 7 finite numbers, got shape {action.shape}")
        raw_obs, _, _, _ = self._env.step(action)
        self._raw_obs = raw_obs
        self.step_count += 1
        success = bool(self._env.check_success())
        contact, force = self.contact.in_contact()
        qpos = raw_obs["robot0_gripper_qpos"]
        self.facts.update(raw_obs["robot0_eef_pos"], float(qpos[0] - qpos[1]), contact)
        truncated = not success and self.step_count >= self.cfg.max_steps
        info = {"success": success, "contact": contact, "contact_force": force}
        return self._observation(raw_obs), float(success), success, truncated, info

    @property
    def max_steps(self) -> int:
        """Control steps after settling before truncation."""
        return self.cfg.max_steps

    def critic_state(self) -> np.ndarray:
        """The privileged vector the critic sees in training (`sim_worker.critic`): task-agnostic
        facts of this step (grasp facts, subgoal progress, the current target relative to the hand
        and its goal, the nearest obstacle, contact, the elapsed fraction of the step budget: the
        actor cannot see the budget, the critic must, to value states near its end); float32,
        `CRITIC_DIM` entries for every task."""
        from sim_worker.critic import critic_vector
        from sim_worker.privileged import privileged_state

        return critic_vector(
            privileged_state(self.raw),
            self._goal,
            self.facts.facts(),
            self._raw_obs["robot0_eef_pos"],
            self.contact.in_contact()[0],
            self.step_count / self.cfg.max_steps,
            self._start,
        )

    def sim_state(self) -> np.ndarray:
        """The flattened MuJoCo state (time, qpos, qvel), as LIBERO's datasets store `states`."""
        return np.asarray(self.raw.sim.get_state().flatten())

    def state_of_robot(self) -> np.ndarray:
        """The current proprioceptive state vector (no rendering, no copy of images)."""
        return _proprio(self._raw_obs)

    def hold_posture(self, joints: np.ndarray | None) -> None:
        """Make `joints` (float [7]) the arm controller's null-space target, which robosuite's
        OSC otherwise holds at the posture it was created with at reset; None gives it that back.
        A real arm's Cartesian impedance controller takes a null-space posture the same way."""
        controller = self.raw.robots[0].controller
        if joints is None:
            if self._own_posture is not None:
                controller.update_initial_joints(self._own_posture)
                self._own_posture = None
            return
        if self._own_posture is None:
            self._own_posture = np.array(controller.initial_joint, dtype=np.float64)
        controller.update_initial_joints(np.asarray(joints, dtype=np.float64))

    def close(self):
        env, self._env = getattr(self, "_env", None), None
        if env is not None:
            env.close()

    def _observation(self, raw_obs: dict) -> Observation:
        images = {}
        for name in self.cfg.cameras:
            # Rotated 180 degrees, as the common VLA LIBERO evaluators feed their models.
            images[name] = np.ascontiguousarray(raw_obs[f"{CAMERAS[name]}_image"][::-1, ::-1])
        return Observation(
            state=_proprio(raw_obs),
            instruction=self.task.instruction,
            task_id=self.task.task_id,
            episode_id=self.episode_id,
            step=self.step_count,
            images=images,
            privileged=self._privileged_fn(self.raw) if self._privileged_fn else {},
        )


def critic_dim(suite: str | None = None, task_index: int | None = None) -> int:
    """Size of the critic's privileged vector (`LiberoEnv.critic_state`): the same for every
    task (`sim_worker.critic.CRITIC_DIM`), so one trainer's critic takes episodes of any task;
    it sizes the trainer's critic input (`agentic-exec train`, `agentic-exec up`). The arguments
    are accepted for callers that name a task; no env is built."""
    from sim_worker.critic import CRITIC_DIM

    return CRITIC_DIM


def _proprio(raw_obs: dict) -> np.ndarray:
    return np.concatenate(
        [
            raw_obs["robot0_eef_pos"],
            raw_obs["robot0_eef_quat"],
            raw_obs["robot0_gripper_qpos"],
            raw_obs["robot0_joint_pos"],
        ]
    ).astype(np.float32)


def _make_env(bddl_file: str, cameras: dict[str, tuple[int, int]]):
    if cameras:
        os.environ.setdefault("MUJOCO_GL", "egl")
    # ControlEnv, not OffScreenRenderEnv: the latter always builds a GL render context (over a
    # second of start-up, and EGL errors at exit) even when no camera is read.
    from libero.libero.envs.env_wrapper import ControlEnv

    kwargs = dict(
        bddl_file_name=bddl_file,
        hard_reset=False,
        use_camera_obs=bool(cameras),
        has_renderer=False,
        has_offscreen_renderer=bool(cameras),
    )
    if cameras:
        height, width = next(iter(cameras.values()))
        kwargs.update(camera_names=[CAMERAS[c] for c in cameras], camera_heights=height, camera_widths=width)
    else:
        kwargs.update(camera_names=[])
    return ControlEnv(**kwargs)

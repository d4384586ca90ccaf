"""Small fakes shared by fast tests: an environment with the episode loop's interface, a
chunked frozen policy, and a synthetic LIBERO-like scene (observations with privileged object
state, demonstrations recorded from them). Real components (servers, supervisor, trainer) are
used around them."""

from __future__ import annotations

import numpy as np

from agentic_exec.contract import STATE, STATE_DIM, BackendMetadata
from agentic_exec.demos import Demo, demo_observation
from agentic_exec.observation import Observation
from agentic_exec.policy import PolicyBackend

HOME = np.array([1.0, 0.0, 0.0, 0.0])


class PointEnv:
    """The end-effector is a point that moves by action[:3] x 5 cm per step; success once it is
    `goal_x` metres along x. `critic_state()` is its position."""

    def __init__(self, max_steps: int = 60, goal_x: float = 10.0):
        self._max_steps, self.goal_x = max_steps, goal_x
        self.timings = {"reset_s": 0.0, "settle_s": 0.0}
        self.step_count = 0
        self.pos = np.zeros(3)

    @property
    def max_steps(self) -> int:
        return self._max_steps

    def _obs(self) -> Observation:
        state = np.zeros(STATE_DIM, dtype=np.float32)
        state[STATE["eef_pos"]], state[STATE["eef_quat_xyzw"]] = self.pos, HOME
        return Observation(state=state, episode_id="ep", task_id="fake/0", step=self.step_count)

    def reset(self, *, seed=None, options=None):
        self.step_count, self.pos = 0, np.zeros(3)
        return self._obs(), {"contact": False, "contact_force": 0.0, "success": False}

    def step(self, action):
        self.pos = self.pos + np.asarray(action[:3], dtype=float) * 0.05
        self.step_count += 1
        success = bool(self.pos[0] >= self.goal_x)
        truncated = not success and self.step_count >= self._max_steps
        info = {"success": success, "contact": False, "contact_force": 0.0}
        return self._obs(), float(success), success, truncated, info

    def critic_state(self) -> np.ndarray:
        return self.pos.astype(np.float32)

    def sim_state(self) -> np.ndarray:
        return np.r_[self.step_count, self.pos]


class ChunkPolicy(PolicyBackend):
    """Moves +x in chunks of 4; records every reset and infer."""

    def __init__(self, speed: float = 0.2):
        self.speed = speed
        self.resets: list[tuple[str, int]] = []
        self.infers = 0

    def metadata(self):
        return BackendMetadata(backend="chunky", version="1", chunk_size=4)

    def reset(self, episode_id, task_id, seed=0):
        self.resets.append((episode_id, seed))

    def infer(self, obs):
        self.infers += 1
        return np.tile(np.array([self.speed, 0, 0, 0, 0, 0, -1], dtype=np.float32), (4, 1))


def scene_observation(step: int = 0, bowl_x: float = 0.1) -> Observation:
    """A step of a scene with one object (bowl_1), one region site and the robot base."""
    state = np.arange(STATE_DIM, dtype=np.float32) / 10 + step / 100
    state[3:7] = [0.9999, 0.01, 0.0, 0.01]  # eef quat xyzw near a half turn about x, like LIBERO's
    privileged = {
        "bowl_1/pos": np.array([bowl_x, 0.2, 0.9], np.float32),
        "bowl_1/quat": np.array([0, 0, 0, 1], np.float32),
        "bowl_1/bbox": np.array([-0.05, -0.05, 0, 0.05, 0.05, 0.04], np.float32),
        "plate_region/pos": np.array([0.3, 0.3, 0.9], np.float32),
        "plate_region/size": np.array([0.1, 0.1, 0.01], np.float32),
        "robot0_base/pos": np.zeros(3, np.float32),
    }
    return Observation(state=state, task_id="libero_spatial/0", episode_id="e", step=step, privileged=privileged)


def scene_demo(n: int, shift: float = 0.0) -> Demo:
    """A demonstration of n steps recorded from `scene_observation`s, as record-demos stores one."""
    rows = [demo_observation(scene_observation(t, 0.1 + shift + t / 100)) for t in range(n)]
    obs = {k: np.stack([r[k] for r in rows]) for k in rows[0]}
    actions = np.tanh(np.linspace(-1, 1, n * 7, dtype=np.float32).reshape(n, 7) + shift)
    return Demo(actions=actions, obs=obs, states=np.random.default_rng(n).normal(size=(n, 9)), attrs={"seed": n})


class ScriptedModes:
    """An agentic policy that answers its decisions with `modes` in turn (EXECUTE after them);
    the episode counts its own decisions."""

    kind, version, generation, reads_oracle_facts = "scripted-modes", 0, 0, False

    def __init__(self, modes=()):
        self.modes = list(modes)

    def new_state(self):
        return {"decisions": 0}

    def act(self, obs, explore, rng, state=None, privileged=None, oracle=None):
        from agentic_exec.contract import ExecutionMode

        i = state["decisions"]
        state["decisions"] += 1
        return (self.modes[i] if i < len(self.modes) else ExecutionMode.EXECUTE), 0.0, 0.0


class SessionLink:
    """A supervisor in this process for the episode loop: each episode one real
    `SupervisionSession` (its quality monitor, rollback targets) deciding with `policy`, no gRPC.
    The sessions stay in `sessions` for a test to compare with."""

    oracle_facts = False

    def __init__(self, policy, references=None, decision_interval: int = 5):
        self.policy, self.references, self.decision_interval = policy, references, decision_interval
        self.sessions = []

    def open(self, episode_id, task_id, low_level_policy, seed, explore=False):
        from agentic_exec.method.policies import PolicyHolder
        from agentic_exec.method.session import EpisodeInfo, SessionConfig, SupervisionSession

        info = EpisodeInfo(episode_id, task_id, low_level_policy, explore, seed)
        session = SupervisionSession(info, SessionConfig(), PolicyHolder(self.policy), self.references)
        self.sessions.append(session)
        return _SessionStream(session)


class _SessionStream:
    oracle_facts = False

    def __init__(self, session):
        self.session = session

    def step(self, step, proprio, action, contact, recovery, privileged=None, oracle=None, pushed=False):
        from agentic_exec.method.session import StepRecord
        from sim_worker.supervision import Directive, reported_action

        record = StepRecord(
            step, np.asarray(proprio), reported_action(action), bool(contact), bool(recovery), pushed=bool(pushed)
        )
        d = self.session.step(record)
        if d is None:
            return None
        target = d.target.pose if d.target is not None else None
        return Directive(d.nominal_step, d.step, d.mode, target, d.q_local, d.q_global, d.policy_version)

    def end(self, success, reason):
        self.session.end("finished", success, reason)

    def cancel(self):
        self.session.end("cancelled")

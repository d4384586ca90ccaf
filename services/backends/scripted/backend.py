"""`ScriptedBackend`: a closed-loop, state-based LIBERO expert behind the PolicyBackend contract.

It stands in for a visuomotor policy on CPU machines. It reads the task's goal from its
BDDL file (`goals.py`), object poses from `Observation.privileged` (`sim_worker.privileged`),
decides its phase from the state it finds (`phases.py`) and emits OSC_POSE deltas
(`control.py`). It is fallible by design: a perception-noise model (`noise.py`) with one
setting, `noise`, misplaces its grasp and place estimates.
"""

from __future__ import annotations

import threading
from dataclasses import dataclass, field

import numpy as np

from agentic_exec.observation import Observation
from agentic_exec.policy import BackendError, BackendMetadata, EpisodeTable, PolicyBackend
from agentic_exec.rotations import quat_to_mat
from agentic_exec.scene import Scene, SceneError
from agentic_exec.task_goals import SUPPORTED, GoalError, JointGoal, TaskGoal, load_goal

from .control import action_for
from .grasps import choose_grasp_angle, grasp_kind
from .joints import JointStateError
from .noise import PerceptionNoise
from .phases import Decision, Percept, Phase, Plan, active_subgoal, decide, finished
from .recovery_off import Commitment, committed_decision, next_believed_subgoal

VERSION = "0.1.0"
#: Default perception noise (m): through `agentic-exec rollout` (5 initial states x 10 tasks)
#: it gave 52% success on libero_spatial and 64% on libero_object; 0.025 gave 44% and 46%.
DEFAULT_NOISE = 0.02
#: Episodes remembered at once; the oldest is forgotten first (there is no end-of-episode call).
MAX_EPISODES = 4096


@dataclass
class _Episode:
    """Per-episode memory: the goal, the current plan, and last step's finger width and
    hand height (the only quantities read across steps: to tell closing from opening, and
    a hand that stopped sinking)."""

    task_id: str
    goal: TaskGoal
    noise: PerceptionNoise
    lock: threading.Lock = field(default_factory=threading.Lock)
    plan: Plan | None = None
    last_phase: Phase | None = None
    last_width: float | None = None
    last_height: float = 0.0
    last_step: int | None = None
    replans: int = 0
    #: recover=false only: what the expert believes about its one attempt per subgoal.
    commitment: Commitment = field(default_factory=Commitment)


class ScriptedBackend(PolicyBackend):
    """The `scripted` backend.

    Options: `noise` (m, >= 0; the standard deviation of its grasp and place estimates,
    see `noise.py`), `chunk_size` (>= 1; the action is repeated over the chunk, so keep 1
    for closed-loop control) and `recover` (default true; false: one attempt per pick and
    place subgoal, a missed or dropped grasp goes unnoticed until the next `Reset`, see
    `recovery_off.py`: a model of a frozen imitation policy, not of a good one). Thread safe:
    episodes are independent and each has its own lock.
    """

    def __init__(self, noise: float = DEFAULT_NOISE, chunk_size: int = 1, recover: bool = True):
        noise = float(noise)
        if not np.isfinite(noise) or noise < 0:
            raise BackendError(f"scripted backend: noise must be a finite number >= 0, got {noise!r}")
        if int(chunk_size) < 1:
            raise BackendError(f"scripted backend: chunk_size must be >= 1, got {chunk_size!r}")
        if not isinstance(recover, bool):
            raise BackendError(f"scripted backend: recover must be true or false, got {recover!r}")
        self.noise = noise
        self.chunk_size = int(chunk_size)
        self.recover = recover
        self._episodes: EpisodeTable[_Episode] = EpisodeTable(MAX_EPISODES)

    def metadata(self) -> BackendMetadata:
        return BackendMetadata(
            backend="scripted",
            version=VERSION,
            chunk_size=self.chunk_size,
            requires_privileged_state=True,
            description=(
                "Scripted closed-loop LIBERO expert that uses privileged object state (poses from the simulator) "
                "and stands in for a visuomotor policy; fallible by design through Gaussian perception noise on "
                f"its grasp and place estimates. Supports {SUPPORTED}."
                + (
                    ""
                    if self.recover
                    else " recover=false: one attempt per subgoal, blind to missed or dropped grasps."
                )
            ),
            settings={
                "noise": f"{self.noise:g}",
                "chunk_size": str(self.chunk_size),
                "recover": str(self.recover).lower(),
            },
        )

    def reset(self, episode_id: str, task_id: str, seed: int = 0) -> None:
        """Start (or restart) an episode; an unsupported or unknown task raises BackendError."""
        if not episode_id:
            raise BackendError("scripted backend: episode_id is empty")
        try:
            goal = load_goal(task_id)
        except GoalError as error:
            raise BackendError(f"scripted backend: {error}") from None
        self._episodes.start(
            episode_id, task_id, _Episode(task_id, goal, PerceptionNoise(self.noise, np.random.default_rng(seed)))
        )

    def infer(self, obs: Observation) -> np.ndarray:
        try:
            episode = self._episodes.get(obs.episode_id, obs.task_id)
        except BackendError as error:
            raise BackendError(f"scripted backend: {error}") from None
        if not obs.privileged:
            raise BackendError("scripted backend requires privileged state (Observation.privileged is empty)")
        with episode.lock:
            try:
                action = self._step(episode, obs)
            except (SceneError, JointStateError) as error:
                raise BackendError(f"scripted backend: {error.args[0]}") from None
        return np.repeat(action[None, :], self.chunk_size, axis=0)

    def debug_state(self, episode_id: str) -> dict:
        """The last phase, plan and replan count of an episode (for tests and tuning)."""
        episode = self._episodes.get(episode_id)
        return {
            "phase": episode.last_phase,
            "plan": episode.plan,
            "replans": episode.replans,
            "commitment": episode.commitment,
        }

    def _step(self, episode: _Episode, obs: Observation) -> np.ndarray:
        qpos = obs.part("gripper_qpos")
        width = float(qpos[0] - qpos[1])
        contiguous = episode.last_step is not None and obs.step == episode.last_step + 1
        width_change = width - episode.last_width if contiguous and episode.last_width is not None else 0.0
        percept = Percept(
            eef_pos=np.asarray(obs.part("eef_pos"), dtype=float),
            eef_rot=quat_to_mat(obs.part("eef_quat_xyzw")),
            width=width,
            width_change=width_change,
            height_change=float(obs.part("eef_pos")[2] - episode.last_height) if contiguous else None,
            wrist=float(obs.part("joint_pos")[6]),
        )
        episode.last_width, episode.last_height, episode.last_step = width, float(obs.part("eef_pos")[2]), obs.step
        scene = Scene(obs.privileged)

        current = episode.plan.subgoal if episode.plan else None
        subgoal = active_subgoal(scene, episode.goal, percept, current)
        if not self.recover:
            subgoal = next_believed_subgoal(scene, episode.goal, percept, subgoal, episode.commitment.believed_done)
        if subgoal is None:  # everything achieved (or, without recovery, believed achieved)
            decision = finished(percept) if self.recover else _hold(percept)
            episode.last_phase = decision.phase
            return action_for(decision, percept)
        if episode.plan is None or episode.plan.subgoal != subgoal:
            episode.plan = self._new_plan(episode, scene, subgoal)
            episode.commitment.start(subgoal)
            episode.last_phase = None
        decision = decide(percept, scene, episode.goal, episode.plan)
        if not self.recover:
            # One attempt: no re-plan, and after the grasp it carries on as if it held the object.
            decision = committed_decision(decision, percept, scene, episode.goal, episode.plan, episode.commitment)
        elif episode.last_phase is not None and decision.phase < min(episode.last_phase, Phase.CLOSE):
            # The phase regressed to reaching (a slip, a miss, a rollback): re-plan with a
            # fresh noise draw. Moves within carrying (LIFT <-> TRANSPORT) are not re-plans.
            episode.plan = self._new_plan(episode, scene, subgoal)
            episode.replans += 1
            decision = decide(percept, scene, episode.goal, episode.plan)
        episode.last_phase = decision.phase
        return action_for(decision, percept)

    def _new_plan(self, episode: _Episode, scene: Scene, subgoal: int) -> Plan:
        goal = episode.goal
        if isinstance(goal.subgoals[subgoal], JointGoal):  # handles and knobs: no grasp-side choice
            return Plan(subgoal=subgoal, noise=episode.noise.draw())
        obj_name = goal.subgoals[subgoal].obj
        obj = scene.body(obj_name)
        others = [body for body in scene.bodies({obj_name}) if "table" not in body.name and "floor" not in body.name]
        others += scene.part_bodies()  # an open drawer or door juts out of its fixture's box
        kind = grasp_kind(goal.categories.get(obj_name, obj_name))
        angle = choose_grasp_angle(kind, obj, others, scene.robot_base)
        return Plan(subgoal=subgoal, noise=episode.noise.draw(), grasp_angle=angle)


def _hold(percept: Percept) -> Decision:
    """Stay where the hand is, fingers open: an attempt believed finished."""
    return Decision(Phase.RETREAT, -1, percept.eef_pos.copy(), None, -1.0, speed=0.0)

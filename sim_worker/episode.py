"""One episode driven by a frozen policy (any `PolicyBackend`), optionally supervised, and the
record it leaves behind.

The loop needs only the small `EpisodeEnv` interface (gymnasium-style `reset`/`step` with the
contact flag and success in `info`), so it runs on LIBERO (`sim_worker.env.LiberoEnv`) and, in
fast tests, on a fake environment.
"""

from __future__ import annotations

import json
import time
import zlib
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Protocol

import numpy as np

from agentic_exec.contract import RECOVERY_MODE_NAMES, STATE, EndReason, ExecutionMode, OracleFacts, Pose
from agentic_exec.observation import Observation
from agentic_exec.policy import PolicyBackend
from sim_worker.action_queue import ActionQueue
from sim_worker.disturbance import DisturbanceConfig, DisturbanceSchedule
from sim_worker.rollback import Rollback, RollbackConfig
from sim_worker.supervision import SupervisorLink

#: `EpisodeRecord.oracle_facts` of a rollback step (the oracle decides on nominal steps only).
_NO_FACTS = OracleFacts().to_row()  # every default is zero or False


class EpisodeEnv(Protocol):
    """What the episode loop needs of an environment (LiberoEnv has it).

    `reset(seed=, options={"init_state": int, "episode_id": str})` -> (Observation, info);
    `step(action float[7])` -> (Observation, reward, terminated, truncated, info) with info keys
    "success" (bool), "contact" (bool, force over threshold) and "contact_force" (N).
    `step_count` counts control steps since reset; `max_steps` is the step budget; `timings`
    holds at least "reset_s" and "settle_s" of the last reset; `critic_state()` is the flat
    privileged vector the critic sees in training (object poses, contact); `sim_state()` (needed
    only to record demonstrations) is the flattened simulator state. An env may also have
    `facts`, a `sim_worker.oracle.FactTracker` following the episode: its facts go to an oracle
    supervisor, and it classifies how a failed episode ended (`EpisodeRecord.failure`). A rollback
    that returns a joint posture needs `hold_posture(joints | None)`: make `joints` the arm
    controller's null-space target, or with None give the controller its own back."""

    step_count: int
    timings: dict

    @property
    def max_steps(self) -> int: ...

    def reset(self, *, seed: int | None = None, options: dict | None = None) -> tuple[Observation, dict]: ...

    def step(self, action) -> tuple[Observation, float, bool, bool, dict]: ...

    def critic_state(self) -> np.ndarray: ...

    def sim_state(self) -> np.ndarray: ...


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


def attempt_seed(seed: int, attempt: int) -> int:
    """The seed the frozen policy is reset with for `attempt` of an episode: the episode's own seed
    for the first attempt, a different one derived from it for every attempt after a rollback.

    A rollback must give the frozen policy a fresh attempt: restarting its randomness from the
    same seed would replay the same mistake (the same perception error, the same sampled noise).
    Derived, so the whole episode stays reproducible from its seed."""
    return seed if attempt == 0 else zlib.crc32(f"{seed}/attempt/{attempt}".encode())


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
    recovery: np.ndarray | None = None  # [T] bool, step taken by a rollback
    #: `EndReason`: "success", "budget" (step budget ran out) or "reset" (a RESET directive).
    end_reason: str = ""
    #: How a failure ended (`sim_worker.oracle.FAILURES`: "budget", "stalled", "dropped",
    #: "missed_grasp", "fell", "reset"); "" for a success or an env without a FactTracker.
    failure: str = ""
    #: Non-EXECUTE directives carried out, in order (mode, q scores, rollback outcome).
    decisions: list[dict] = field(default_factory=list)
    timings: dict[str, float] = field(default_factory=dict)
    #: With `record`: `agentic_exec.demos.demo_observation` of the observation before each
    #: step, stacked [T, ...] per key, and the flattened MuJoCo state before each step [T, n].
    observations: dict[str, np.ndarray] | None = None
    sim_states: np.ndarray | None = None
    #: With `explore`: the critic's privileged vector sent with each step's record [T, P]
    #: (a teacher's episodes become imitation data from it, `sim_worker.teacher`).
    critic: np.ndarray | None = None
    #: With `explore` or `save_facts`, a supervisor and a FactTracker: the simulator's
    #: `OracleFacts.to_row` with each step's record [T, F] (row t: after control step t; zeros on
    #: rollback steps), so the oracle can label any supervisor's decisions afterwards
    #: (`sim_worker.teacher`, the warm start's later rounds) and `agentic-exec eval` can tell
    #: what each decision met (`agentic_exec.method.degradation`).
    oracle_facts: np.ndarray | None = None

    def summary(self) -> dict:
        """JSON-able one-line description (no arrays)."""
        return {
            **asdict(self.spec),
            "task_id": self.spec.task_id,
            "episode_id": self.spec.episode_id,
            "success": self.success,
            "steps": self.steps,
            "disturbed_at": self.disturbed_at,
            "end_reason": self.end_reason,
            "failure": self.failure,
            "recoveries": {m: sum(d["mode"] == m for d in self.decisions) for m in RECOVERY_MODE_NAMES},
            "recovery_steps": int(self.recovery.sum()) if self.recovery is not None else 0,
            "decisions": self.decisions,
            "timings": {k: round(v, 4) for k, v in self.timings.items()},
        }

    def save(self, directory: Path) -> Path:
        """Write arrays and summary to `<directory>/<suite>_t<task>_i<init>_s<seed>.npz`."""
        from sim_worker.run_dir import episode_file_name

        directory.mkdir(parents=True, exist_ok=True)
        s = self.spec
        path = directory / episode_file_name(s.suite, s.task_index, s.init_state, s.seed)
        np.savez_compressed(
            path,
            actions=self.actions,
            policy_actions=self.policy_actions,
            proprio=self.proprio,
            contact=self.contact,
            contact_force=self.contact_force,
            recovery=self.recovery if self.recovery is not None else np.zeros(self.steps, dtype=bool),
            success=np.bool_(self.success),
            disturbed_at=np.int64(-1 if self.disturbed_at is None else self.disturbed_at),
            summary=np.array(json.dumps(self.summary())),
            **({f"obs.{k}": v for k, v in self.observations.items()} if self.observations is not None else {}),
            **({"sim_states": self.sim_states} if self.sim_states is not None else {}),
            **({"critic": self.critic} if self.critic is not None else {}),
            **({"oracle_facts": self.oracle_facts} if self.oracle_facts is not None else {}),
        )
        return path


def run_episode(
    env: EpisodeEnv,
    policy: PolicyBackend,
    spec: EpisodeSpec,
    disturbance: DisturbanceConfig,
    supervisor: SupervisorLink | None = None,
    rollback: RollbackConfig | None = None,
    explore: bool = False,
    record: bool = False,
    save_facts: bool = False,
) -> EpisodeRecord:
    """Run one episode to success, the step budget or a RESET directive.

    With a supervisor, every control step goes to it (a decision interval's steps in one
    message, `sim_worker.supervision`) and its directives are carried out: RETRY/REPAIR servo
    the end-effector to the target pose with the gripper open, or as the directive asks (these
    recovery steps count toward the budget but not as nominal steps), after which the queued
    low-level actions are dropped and the frozen policy's episode is Reset with a fresh attempt
    seed (`attempt_seed`); RESET ends the episode as a failure. The disturbance applies at its
    control steps, whatever runs then. `explore` asks the supervisor to sample modes (training);
    then the critic's privileged state goes with every step record. A supervisor that asks for
    oracle facts (the oracle, a diagnostic) gets the env's `facts` with every step record.
    `record` keeps every step's demonstration observation and simulator state
    (`agentic-exec record-demos`). `save_facts` keeps the env's oracle facts of every step record
    (`EpisodeRecord.oracle_facts`, as `explore` does); they are read-only observations of the
    simulator, so the episode runs the same with and without them.
    """
    t_start = time.perf_counter()
    options = {"init_state": spec.init_state, "episode_id": spec.episode_id}
    if disturbance.placement > 0:
        options["placement_jitter"] = disturbance.placement
    obs, info = env.reset(seed=spec.seed, options=options)
    policy.reset(spec.episode_id, spec.task_id, attempt_seed(spec.seed, 0))
    schedule = DisturbanceSchedule(disturbance, env.max_steps, spec.seed)
    queue = ActionQueue(policy)
    stream = None
    if supervisor is not None:
        stream = supervisor.open(spec.episode_id, spec.task_id, policy.metadata().policy_name, spec.seed, explore)
    tracker = getattr(env, "facts", None)
    send_facts = stream is not None and stream.oracle_facts
    if send_facts and tracker is None:
        raise ValueError("the supervisor's policy reads oracle facts, and this environment has no FactTracker")
    attempt = 0
    rollback_cfg = rollback or RollbackConfig()
    servo: Rollback | None = None
    decisions: list[dict] = []
    t_loop = time.perf_counter()
    actions, policy_actions, proprio, contact, force, recovery = [], [], [obs.state], [], [], []
    env_ms = 0.0
    reason = EndReason.BUDGET
    recorded: list[dict[str, np.ndarray]] = []
    sim_states: list[np.ndarray] = []
    critics: list[np.ndarray] = []
    fact_rows: list[np.ndarray] = []
    keep_facts = (explore or save_facts) and tracker is not None
    if record:
        from agentic_exec.demos import demo_observation
    try:
        while True:
            servo_action = servo.next_action(_pose(obs), obs.state[STATE["joint_pos"]]) if servo is not None else None
            if servo is not None and servo_action is None:
                if servo.joints is not None:
                    env.hold_posture(None)
                pose = _pose(obs)
                decisions[-1].update(
                    rollback=servo.outcome,
                    rollback_steps=servo.steps,
                    rollback_error_m=round(float(np.linalg.norm(pose.pos - servo.target.pos)), 4),
                )
                servo = None
            in_recovery = servo_action is not None
            policy_action = servo_action if in_recovery else queue.next(obs)
            action, disturbed = schedule.apply(env.step_count, policy_action)
            if tracker is not None:
                tracker.note_disturbance(disturbed)
            if record:
                recorded.append(demo_observation(obs, images=True))
                sim_states.append(env.sim_state())
            t0 = time.perf_counter()
            obs, _, terminated, truncated, info = env.step(action)
            env_ms += (time.perf_counter() - t0) * 1e3
            actions.append(action)
            policy_actions.append(policy_action)
            proprio.append(obs.state)
            contact.append(info["contact"])
            force.append(info["contact_force"])
            recovery.append(in_recovery)
            if terminated or truncated:
                reason = EndReason.SUCCESS if info["success"] else EndReason.BUDGET
                break
            if stream is None:
                continue
            critic = env.critic_state() if explore else None
            if critic is not None:
                critics.append(critic)
            facts = tracker.facts() if (send_facts or keep_facts) and not in_recovery else None
            if keep_facts:
                fact_rows.append(facts.to_row() if facts is not None else _NO_FACTS)
            if not send_facts:
                facts = None
            step = env.step_count - 1
            directive = stream.step(
                step, obs.state, action, info["contact"], in_recovery, critic, oracle=facts, pushed=disturbed
            )
            if directive is None or directive.mode is ExecutionMode.EXECUTE:
                continue
            decisions.append(_decision_row(directive))
            if directive.mode is ExecutionMode.RESET:
                reason = EndReason.RESET
                break
            # Queued actions were planned for a state the robot is about to leave.
            queue.drop()
            attempt += 1
            policy.reset(spec.episode_id, spec.task_id, attempt_seed(spec.seed, attempt))
            held = rollback_cfg if directive.gripper is None else rollback_cfg.replace(gripper=directive.gripper)
            if directive.joints is not None:
                if not hasattr(env, "hold_posture"):
                    raise ValueError("the supervisor asks for a joint posture and this environment cannot hold one")
                env.hold_posture(directive.joints)
            servo = Rollback(directive.target, held, directive.joints)
    except BaseException:
        if stream is not None:
            stream.cancel()
        raise
    finally:  # ended during a posture rollback, normally or not: the controller gets its own back
        if servo is not None and servo.joints is not None:
            env.hold_posture(None)
    if servo is not None:  # the episode ended during a rollback
        decisions[-1].update(rollback="interrupted", rollback_steps=servo.steps)
    if stream is not None:
        stream.end(reason == EndReason.SUCCESS, reason)
    steps = len(actions)
    infer = np.array(queue.infer_ms or [0.0])
    timings = {
        "reset_s": env.timings["reset_s"],
        "settle_s": env.timings["settle_s"],
        "wall_s": time.perf_counter() - t_start,
        "loop_s": time.perf_counter() - t_loop,
        "env_step_ms": env_ms / max(steps, 1),
        "infer_ms_mean": float(infer.mean()),
        "infer_ms_p50": float(np.percentile(infer, 50)),
        "infer_ms_p99": float(np.percentile(infer, 99)),
        "infer_calls": float(len(queue.infer_ms)),
    }
    return EpisodeRecord(
        spec=spec,
        success=reason == EndReason.SUCCESS,
        steps=steps,
        disturbed_at=schedule.start if schedule.start is not None and schedule.start < steps else None,
        actions=np.asarray(actions, dtype=np.float32),
        policy_actions=np.asarray(policy_actions, dtype=np.float32),
        proprio=np.asarray(proprio, dtype=np.float32),
        contact=np.asarray(contact, dtype=bool),
        contact_force=np.asarray(force, dtype=np.float32),
        recovery=np.asarray(recovery, dtype=bool),
        end_reason=reason,
        failure=tracker.classify(reason) if tracker is not None else "",
        decisions=decisions,
        timings=timings,
        observations={k: np.stack([row[k] for row in recorded]) for k in recorded[0]} if recorded else None,
        sim_states=np.asarray(sim_states) if record and sim_states else None,
        critic=np.asarray(critics, dtype=np.float32) if critics else None,
        oracle_facts=np.stack(fact_rows) if fact_rows else None,
    )


def _pose(obs: Observation) -> Pose:
    return Pose.from_state(obs.state)


def _decision_row(directive) -> dict:
    row = {
        "nominal_step": directive.nominal_step,
        "step": directive.step,
        "mode": directive.mode.name,
        "q_local": round(directive.q_local, 4),
        "q_global": round(directive.q_global, 4),
        "policy_version": directive.policy_version,
    }
    if directive.target is not None:
        row["target_pos"] = [round(float(v), 4) for v in directive.target.pos]
    return row

"""The oracle supervisor (`--supervisor oracle`): an agentic policy that decides on privileged
simulator facts instead of the actor observation. **A diagnostic for measurement only**: no
deployment has these facts. It bounds what an agentic policy can add on top of a frozen policy
with the project's recovery mechanisms (docs/oracle.md).

It chooses among the same modes, and its RETRY / REPAIR go through the same machinery as every
other policy's: the session picks the rollback target from the nominal history
(`recovery.select_target`), the worker servos there with the gripper open and restarts the
frozen policy with a fresh attempt seed. Only *when* and *which* mode differ.

At each decision, with f the newest step's `OracleFacts` and the session's memory of the
previous decision's counters:

1. a goal object fell off the table: RESET (nothing can bring it back; end the episode now);
2. `max_recoveries` rollbacks spent this episode: EXECUTE (do not burn the budget on loops);
2a. with `after_push` (`--supervisor oracle-push`): while a push of the disturbance setting goes
   on, EXECUTE (a rollback would be pushed too); once it ended since the last decision: RETRY, at
   the first decision after it, while the RETRY horizon (15 nominal steps) still holds the poses
   from before it;
3. a grasp closed on nothing, or a held object was let go off its target, since the last
   decision: RETRY (back to just before, and a fresh attempt of the frozen policy);
4. a held object slipped out of the closed fingers since the last decision: REPAIR (further
   back, out of contact);
5. in contact for `collision_steps` steps holding nothing: REPAIR (out of the collision);
6. the arm stood still for `stall_steps` steps: RETRY, or REPAIR when the previous recovery was
   already a stall RETRY and no subgoal has been achieved since;
7. otherwise EXECUTE.

A rule that REPAIRs right after every push, tried on the first Diffusion Policies, won nothing
back (docs/oracle.md, "Measured"); rule 2a RETRYs instead and is off by default, so that "oracle"
stays the supervisor of the headroom table (docs/results/dp_recovery.md measures both).
"""

from __future__ import annotations

from dataclasses import dataclass

from agentic_exec.config import Config
from agentic_exec.contract import ORACLE, ORACLE_PUSH, ExecutionMode, OracleFacts
from agentic_exec.method.policies import AgenticPolicy


class OracleConfig(Config):
    """Constants of `OraclePolicy`."""

    stall_steps: int = 30
    """Consecutive still steps (grip site moving < 1 mm) that count as stuck (1.5 s at 20 Hz;
    a close or a release lasts well under that)."""
    collision_steps: int = 10
    """Consecutive contact steps, holding nothing, that count as a collision."""
    max_recoveries: int = 6
    """RETRY / REPAIR per episode, after which the oracle only EXECUTEs."""
    after_push: bool = False
    """RETRY at the first decision after a push ends (rule 2a; `oracle-push`)."""

    def check(self) -> list[str]:
        names = ("stall_steps", "collision_steps", "max_recoveries")
        return [f"{n}={getattr(self, n)} must be >= 1" for n in names if getattr(self, n) < 1]


@dataclass
class OracleState:
    """One session's memory: the counters at the previous decision and the recoveries so far."""

    misses: int = 0
    drops: int = 0
    misplaced: int = 0
    disturbed_steps: int = 0
    recoveries: int = 0
    last_recovery: str = ""
    progress_at_recovery: int = -1

    def see(self, facts: OracleFacts) -> None:
        """Remember the event counters of `facts`: events up to now count as handled."""
        self.misses, self.drops, self.misplaced = facts.misses, facts.drops, facts.misplaced
        if not facts.disturbed:  # a push still going on is handled once it is over
            self.disturbed_steps = facts.disturbed_steps


# The oracle's detectors, one implementation: its rules and the degradation labels of
# `agentic-exec eval` (agentic_exec/method/degradation.py) both read them.


def grasp_event(f: OracleFacts, seen: OracleState) -> str:
    """The grasp event since the counters `seen` remembers: "miss" (a grasp closed on nothing),
    "misplaced" (a held object let go off its target), "drop" (it slipped out of the closed
    fingers) or "" (none), tested in that order."""
    if f.misses > seen.misses:
        return "miss"
    if f.misplaced > seen.misplaced:
        return "misplaced"
    if f.drops > seen.drops:
        return "drop"
    return ""


def push_ended(f: OracleFacts, seen: OracleState) -> bool:
    """A disturbance replaced actions since the counters `seen` remembers, and it is over."""
    return f.disturbed_steps > seen.disturbed_steps and not f.disturbed


def collided(f: OracleFacts, cfg: OracleConfig) -> bool:
    """In contact for `collision_steps` steps in a row, holding nothing."""
    return f.contact_steps >= cfg.collision_steps and not f.holding


def stalled(f: OracleFacts, cfg: OracleConfig) -> bool:
    """The arm stood still for `stall_steps` steps."""
    return f.still_steps >= cfg.stall_steps


class OraclePolicy(AgenticPolicy):
    """Decides from `OracleFacts` (see the module docstring); deterministic, log_prob 0.
    `act` without facts raises ValueError (the supervisor reports it as a broken episode)."""

    kind = ORACLE
    reads_oracle_facts = True

    def __init__(self, config: OracleConfig | None = None):
        self.config = config or OracleConfig()
        if self.config.after_push:
            self.kind = ORACLE_PUSH

    def new_state(self) -> OracleState:
        return OracleState()

    def act(self, obs, explore, rng, state=None, privileged=None, oracle=None):
        if not isinstance(oracle, OracleFacts):
            raise ValueError("the oracle policy needs the simulator's OracleFacts with every decision step")
        state = state if state is not None else self.new_state()
        mode, why = self._choose(oracle, state)
        state.see(oracle)
        if mode in (ExecutionMode.RETRY, ExecutionMode.REPAIR):
            state.recoveries += 1
            state.last_recovery, state.progress_at_recovery = why, oracle.progress
        return mode, 0.0, 0.0

    def _choose(self, f: OracleFacts, state: OracleState) -> tuple[ExecutionMode, str]:
        cfg = self.config
        if f.fallen:
            return ExecutionMode.RESET, "fallen"
        if state.recoveries >= cfg.max_recoveries:
            return ExecutionMode.EXECUTE, ""
        if cfg.after_push and f.disturbed:
            return ExecutionMode.EXECUTE, ""  # a rollback now would be pushed too; the push rule follows
        if cfg.after_push and push_ended(f, state):
            return ExecutionMode.RETRY, "push"
        event = grasp_event(f, state)
        if event:
            return (ExecutionMode.REPAIR if event == "drop" else ExecutionMode.RETRY), event
        if collided(f, cfg):
            return ExecutionMode.REPAIR, "collision"
        if stalled(f, cfg):
            again = state.last_recovery == "stall" and f.progress <= state.progress_at_recovery
            return (ExecutionMode.REPAIR if again else ExecutionMode.RETRY), "stall"
        return ExecutionMode.EXECUTE, ""

    def describe(self) -> dict:
        return {**super().describe(), "diagnostic": True, "config": self.config.to_dict()}

"""The types every process of agentic-exec shares, in one place low in the tree.

- The proprioceptive state layout (`STATE_LAYOUT`) that observations, step records and the
  actor's history rows all use, and the history row layout (`ROW_DIM` and its slices).
- `ExecutionMode`, the agentic policy's action, whose values are the wire values of the proto
  enum `agentic_exec.v1.ExecutionMode`, and `RECOVERY_MODE_NAMES`.
- The agentic policy's defaults that several settings name: the decision interval K and the
  history length L (`DECISION_INTERVAL`, `HISTORY_LENGTH`), the hidden sizes of the actor-critic
  (`HIDDEN_SIZES`), and the fixed policies by name (`POLICY_NAMES`).
- `EndReason`, why an episode ended, as the worker reports it.
- `Pose`, an end-effector pose as rollback targets and the rollback servo use it.
- `BackendMetadata`, what a frozen low-level policy needs and produces.
- `OracleFacts`, the privileged facts the oracle supervisor reads (a diagnostic, docs/oracle.md).

Nothing here imports torch, gRPC or the simulator, so every process can import it cheaply.
See docs/method.md for how these are used.
"""

from __future__ import annotations

from dataclasses import dataclass, field, fields
from enum import IntEnum, StrEnum

import numpy as np

#: (name, size) of each slice of the proprioceptive state, in order; quaternions are (x, y, z, w)
#: as robosuite reports them.
STATE_LAYOUT: tuple[tuple[str, int], ...] = (
    ("eef_pos", 3),
    ("eef_quat_xyzw", 4),
    ("gripper_qpos", 2),
    ("joint_pos", 7),
)
STATE_DIM = sum(size for _, size in STATE_LAYOUT)


def state_slices(layout: tuple[tuple[str, int], ...] = STATE_LAYOUT) -> dict[str, slice]:
    """Name -> slice into the state vector, following `layout`."""
    out, start = {}, 0
    for name, size in layout:
        out[name] = slice(start, start + size)
        start += size
    return out


#: Slices of the state vector by name ("eef_pos", "eef_quat_xyzw", "gripper_qpos", "joint_pos").
STATE = state_slices()

#: The actor's history row: [proprio (16), low-level action (7), q_local, q_global] of one nominal step.
PROPRIO_DIM = STATE_DIM
ACTION_DIM = 7
ROW_DIM = PROPRIO_DIM + ACTION_DIM + 2
ROW_PROPRIO = slice(0, PROPRIO_DIM)
ROW_ACTION = slice(PROPRIO_DIM, PROPRIO_DIM + ACTION_DIM)
ROW_Q_LOCAL = ROW_DIM - 2
ROW_Q_GLOBAL = ROW_DIM - 1


class ExecutionMode(IntEnum):
    """The agentic policy's action; values are the wire values of the proto enum."""

    EXECUTE = 0
    RETRY = 1
    REPAIR = 2
    RESET = 3


N_MODES = len(ExecutionMode)
#: Modes that intervene, by name, in the order reports list them.
RECOVERY_MODE_NAMES: tuple[str, ...] = ("RETRY", "REPAIR", "RESET")
#: Modes that roll the arm back to an earlier pose (and so have a target).
ROLLBACK_MODES = frozenset({ExecutionMode.RETRY, ExecutionMode.REPAIR})

#: K: the agentic policy decides after every K-th nominal step (docs/method.md). The supervisor,
#: the trainer and a checkpoint must agree on it; this is every setting's default.
DECISION_INTERVAL = 5
#: L: nominal steps in the actor observation, which is L history rows of ROW_DIM values.
HISTORY_LENGTH = 20
#: Hidden layer sizes of the actor and of the critic (CleanRL's 2 x 256 for vector observations).
HIDDEN_SIZES: tuple[int, ...] = (256, 256)

#: The fixed agentic policies by name (`agentic_exec.method.by_name.make_policy`); anything else
#: a supervisor is given is the path of a learned checkpoint. The oracle is a diagnostic on
#: privileged simulator facts (docs/oracle.md).
ALWAYS_EXECUTE, THRESHOLD, ORACLE = "always-execute", "threshold", "oracle"
#: The oracle with its after-push rule: a rollback at the first decision after a push ends.
ORACLE_PUSH = "oracle-push"
POLICY_NAMES: tuple[str, ...] = (ALWAYS_EXECUTE, THRESHOLD, ORACLE, ORACLE_PUSH)
#: The supervisors an evaluation grid runs when none are named.
DEFAULT_SUPERVISORS: tuple[str, ...] = (ALWAYS_EXECUTE, THRESHOLD, ORACLE)


class EndReason(StrEnum):
    """Why an episode ended (`EpisodeEnd.reason`, `EpisodeRecord.end_reason`); the values are
    what travels on the wire and into episodes.jsonl."""

    SUCCESS = "success"
    """The task was achieved."""
    BUDGET = "budget"
    """The step budget ran out."""
    RESET = "reset"
    """The agentic policy chose RESET."""


@dataclass(frozen=True)
class Pose:
    """End-effector position (m, world) and orientation quaternion (x, y, z, w)."""

    pos: np.ndarray
    quat: np.ndarray

    @classmethod
    def of(cls, pos, quat) -> Pose:
        return cls(np.asarray(pos, dtype=float).copy(), np.asarray(quat, dtype=float).copy())

    @classmethod
    def from_state(cls, state: np.ndarray) -> Pose:
        """The pose in a proprioceptive state vector laid out as STATE_LAYOUT."""
        return cls.of(state[STATE["eef_pos"]], state[STATE["eef_quat_xyzw"]])


@dataclass(frozen=True)
class BackendMetadata:
    """What a frozen low-level policy needs and produces; mirrors `agentic_exec.v1.PolicyMetadata`."""

    backend: str
    version: str
    action_dim: int = ACTION_DIM
    chunk_size: int = 1
    #: camera name -> (height, width); empty means state only.
    cameras: dict[str, tuple[int, int]] = field(default_factory=dict)
    state_layout: tuple[tuple[str, int], ...] = STATE_LAYOUT
    requires_privileged_state: bool = False
    description: str = ""
    settings: dict[str, str] = field(default_factory=dict)

    @property
    def state_dim(self) -> int:
        return sum(size for _, size in self.state_layout)

    @property
    def policy_name(self) -> str:
        """The frozen policy as the supervisor knows it, which picks its reference libraries: the
        backend's name, followed for a backend of trained weights by the first 8 hex digits of
        their digest (settings["weights"]), so that two checkpoints of one backend never share a
        library (each has its own successful trajectories)."""
        weights = self.settings.get("weights", "")
        return f"{self.backend}-{weights[:8]}" if weights else self.backend


@dataclass(frozen=True)
class OracleFacts:
    """What the simulator knows about an episode at one step; mirrors `agentic_exec.v1.OracleFacts`.

    Only the oracle supervisor reads them (docs/oracle.md): a measurement of what an ideal
    supervisor could add, which no deployment can use. The worker computes them from the
    simulator's state (`sim_worker/oracle.py`). Counters are cumulative over the episode, streaks
    count consecutive steps up to this one."""

    holding: bool = False
    """A goal object is held: both fingers touch it."""
    closed_empty: bool = False
    """The fingers stand closed with nothing between them."""
    misses: int = 0
    """Grasps that closed on nothing so far."""
    drops: int = 0
    """Times a held goal object left the closed hand before it was placed."""
    fallen: bool = False
    """A goal object fell off the table."""
    contact_steps: int = 0
    """Consecutive steps with the contact flag set."""
    still_steps: int = 0
    """Consecutive steps in which the grip site moved less than 1 mm."""
    progress: int = 0
    """Pick-and-place subgoals achieved by the task's geometric tests."""
    subgoals: int = 0
    """Pick-and-place subgoals of the task."""
    misplaced: int = 0
    """Times the fingers opened and let a held goal object go where its subgoal does not hold."""
    obstacle_steps: int = 0
    """Consecutive steps in which the robot touches an obstacle: an object or fixture of the scene
    that no subgoal names (neither moved nor a target); the table does not count."""
    disturbed_steps: int = 0
    """Control steps so far whose action a disturbance replaced (the disturbance setting's push)."""
    disturbed: bool = False
    """This step's action was replaced by a disturbance."""

    def to_row(self) -> np.ndarray:
        """The facts as one int32 row in field order (an episode file's `oracle_facts`)."""
        return np.array([int(getattr(self, f.name)) for f in fields(self)], dtype=np.int32)

    @classmethod
    def from_row(cls, row) -> OracleFacts:
        """Inverse of `to_row`. A shorter row (an episode file written before later fields were
        added) leaves those fields at their defaults; a longer one is an error."""
        if len(row) > len(fields(cls)):
            raise ValueError(f"an OracleFacts row has {len(fields(cls))} values, got {len(row)}")
        # annotations are strings here (postponed evaluation)
        return cls(*(bool(v) if f.type == "bool" else int(v) for f, v in zip(fields(cls), row, strict=False)))

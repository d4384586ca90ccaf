"""The scripted expert without self-recovery (`--option recover=false`): a model of a frozen,
open-loop imitation policy, not of a good one.

With recovery (the default) the expert re-plans from whatever state it finds: a grasp that
closed on nothing opens and approaches again, a dropped object is picked up again. A policy
imitating demonstrations does neither: demonstrations hold no misses, so once its fingers have
closed it carries on as if the object were in the hand. This module gives the expert that
blindness, still decided from state and phase, never from elapsed time:

- one attempt per pick-and-place subgoal: one noise draw, no re-plan when the phase regresses;
- the attempt commits when the expert first decides CLOSE; it then remembers where the object
  sat relative to the hand (`Commitment.offset`, `Commitment.rot`);
- committed, whenever the state says the object is not in the hand (a miss, a slip, a drop),
  it carries a *phantom* object at that remembered offset instead: lift, transport over the
  target, lower, release, exactly as it would carry the real one;
- once it has released over the target (really or not) it believes the subgoal done and moves
  on to the next one it does not believe done; with none left it holds still, fingers open.

Only `Reset` (a new episode, or the restart a supervisor's RETRY/REPAIR triggers) clears the
commitment. Articulated subgoals (Open, Close, Turnon, Turnoff) keep their closed-loop logic.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from agentic_exec.scene import Body, Scene, subgoal_satisfied
from agentic_exec.task_goals import JointGoal, PlaceGoal, TaskGoal

from .articulated import joint_goal_done
from .phases import Decision, Percept, Phase, Plan, _carry, place_slot

#: Phases in which the expert is carrying, or placing, what it believes it holds.
_CARRYING = (Phase.CLOSE, Phase.LIFT, Phase.TRANSPORT, Phase.LOWER, Phase.RELEASE)


@dataclass
class Commitment:
    """What the expert believes about its attempts in one episode (cleared by `Reset`)."""

    subgoal: int | None = None
    #: World offset object origin - grip site, and the object's rotation, at the close; None
    #: until the attempt at `subgoal` has committed.
    offset: np.ndarray | None = None
    rot: np.ndarray | None = None
    #: Subgoals the expert released over their target, whether or not the object is there.
    believed_done: set[int] = field(default_factory=set)

    def start(self, subgoal: int) -> None:
        """A new attempt at `subgoal`: nothing committed yet."""
        self.subgoal, self.offset, self.rot = subgoal, None, None

    @property
    def committed(self) -> bool:
        return self.offset is not None


def next_believed_subgoal(
    scene: Scene, goal: TaskGoal, percept: Percept, candidate: int | None, believed_done: set[int]
) -> int | None:
    """`candidate` (what the closed-loop expert would work on) unless the expert believes it
    done; then the first subgoal neither achieved nor believed done; None when there is none."""
    if candidate is None or candidate not in believed_done:
        return candidate
    for k, sub in enumerate(goal.subgoals):
        if k in believed_done:
            continue
        done = joint_goal_done(scene, goal, sub, percept=percept) if isinstance(sub, JointGoal) else None
        if not (done if done is not None else subgoal_satisfied(scene, sub)):
            return k
    return None


def committed_decision(
    decision: Decision, percept: Percept, scene: Scene, goal: TaskGoal, plan: Plan, commitment: Commitment
) -> Decision:
    """The closed-loop `decision` for this step, made blind to a missed or lost grasp (see the
    module docstring). Pure but for `commitment`, which it updates."""
    sub = goal.subgoals[plan.subgoal]
    if not isinstance(sub, PlaceGoal):
        return decision
    obj = scene.body(sub.obj)
    if not commitment.committed:
        if decision.phase is Phase.CLOSE:
            commitment.offset, commitment.rot = obj.pos - percept.eef_pos, obj.rot.copy()
        return decision
    if decision.phase not in _CARRYING and decision.phase is not Phase.RETREAT:
        # The object is not in the hand, but the expert does not notice: it carries a phantom.
        phantom = Body(obj.name, percept.eef_pos + commitment.offset, commitment.rot, obj.bbox)
        decision = _carry(percept, scene, sub, phantom, plan, place_slot(goal, plan.subgoal))
    if decision.phase in (Phase.RELEASE, Phase.RETREAT):
        commitment.believed_done.add(plan.subgoal)
    return decision

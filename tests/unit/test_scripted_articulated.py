"""Articulated-object primitives of the scripted expert on hand-built states (no simulator).

The scenes mirror LIBERO's: a wooden cabinet whose drawers slide along world -y (open at
joint positions below -0.14), a stove knob turning about world z (on from 0.5 rad). Goals are
parsed from the installed BDDL files; the joint entries follow `sim_worker.privileged`.
"""

from __future__ import annotations

import textwrap

import numpy as np
import pytest

from agentic_exec.scene import Scene
from agentic_exec.task_goals import GoalError, JointGoal, PlaceGoal, load_goal, parse_goal
from services.backends.scripted.articulated import joint_goal_done
from services.backends.scripted.joints import joint_states, relation_holds
from services.backends.scripted.noise import NoiseDraw
from services.backends.scripted.phases import Percept, Phase, Plan, active_subgoal, decide, place_slot

DOWN = np.diag([1.0, -1.0, -1.0])
UPRIGHT = np.array([0.0, 0.0, 0.0, 1.0], dtype=np.float32)
CABINET_AT = np.array([0.03, -0.245, 0.905])
#: Middle drawer handle bar when closed (world box) and its drawer box.
HANDLE = np.array([-0.01, -0.148, 1.007, 0.08, -0.132, 1.024])
DRAWER = np.array([-0.085, -0.336, 0.984, 0.134, -0.132, 1.053])
KNOB_AT = np.array([-0.40, 0.21, 0.905])
CABINET = ("wooden_cabinet_1", "wooden_cabinet")


def f32(values) -> np.ndarray:
    return np.asarray(values, dtype=np.float32)


def cabinet_state(middle: float = 0.0, top: float = 0.0) -> dict[str, np.ndarray]:
    """A wooden cabinet (three drawers, 7 cm apart) with the given top/middle positions, and a stove."""
    positions = [top, middle, 0.0]
    handles, parts = [], []
    for k, q in enumerate(positions):
        shift = np.array([0.0, -q, 0.07 * (1 - k)] * 2)  # q < 0 pulls a drawer out along +y
        handles.append(HANDLE + shift)
        parts.append(DRAWER + shift)
    return {
        "wooden_cabinet_1/pos": f32(CABINET_AT),
        "wooden_cabinet_1/quat": UPRIGHT,
        "wooden_cabinet_1/bbox": f32([-0.12, -0.11, 0.0, 0.13, 0.11, 0.223]),
        "wooden_cabinet_1/joints": f32(positions),
        "wooden_cabinet_1/joint_axes": f32([[0.0, -1.0, 0.0]] * 3),
        "wooden_cabinet_1/joint_anchors": f32([CABINET_AT] * 3),
        "wooden_cabinet_1/joint_hinge": f32([0, 0, 0]),
        "wooden_cabinet_1/joint_ranges": f32([[-0.16, 0.01]] * 3),
        "wooden_cabinet_1/joint_handles": f32(handles),
        "wooden_cabinet_1/joint_parts": f32(parts),
        "wooden_cabinet_1_top_region/pos": f32([0.023, -0.255, 1.09]),
        "wooden_cabinet_1_top_region/quat": UPRIGHT,
        "wooden_cabinet_1_top_region/size": f32([0.03, 0.076, 0.1]),
        "wooden_cabinet_1_top_region/joint_index": f32([0]),
        "wooden_cabinet_1_middle_region/pos": f32([0.023, -0.255, 1.02]),
        "wooden_cabinet_1_middle_region/quat": UPRIGHT,
        "wooden_cabinet_1_middle_region/size": f32([0.03, 0.076, 0.1]),
        "wooden_cabinet_1_middle_region/joint_index": f32([1]),
    }


def stove_state(knob: float = 0.0) -> dict[str, np.ndarray]:
    c, s = np.cos(knob), np.sin(knob)
    tip = KNOB_AT[:2] + 0.05 * np.array([-c, -s])  # the lever's far end (its handle)
    return {
        "flat_stove_1/pos": f32(KNOB_AT),
        "flat_stove_1/quat": UPRIGHT,
        "flat_stove_1/bbox": f32([-0.05, -0.095, -0.02, 0.245, 0.095, 0.05]),
        "flat_stove_1/joints": f32([knob]),
        "flat_stove_1/joint_axes": f32([[0.0, 0.0, 1.0]]),
        "flat_stove_1/joint_anchors": f32([KNOB_AT]),
        "flat_stove_1/joint_hinge": f32([1]),
        "flat_stove_1/joint_ranges": f32([[-0.005, 2.1]]),
        "flat_stove_1/joint_handles": f32([[*(tip - 0.003), 0.905, *(tip + 0.003), 0.918]]),
        "flat_stove_1/joint_parts": f32([[*(KNOB_AT[:2] - 0.05), 0.905, *(KNOB_AT[:2] + 0.05), 0.955]]),
    }


def percept(eef, width, width_change=0.0) -> Percept:
    return Percept(np.asarray(eef, dtype=float), DOWN, width, width_change, None, 0.0)


def handle_center(state, k=1) -> np.ndarray:
    box = state["wooden_cabinet_1/joint_handles"][k].astype(float)
    return (box[:3] + box[3:]) / 2


def test_goals_order_preconditions_and_closes():
    drawer = load_goal("libero_10/3").subgoals  # bowl in the (open) bottom drawer, then close it
    assert [type(sub).__name__ for sub in drawer] == ["JointGoal", "PlaceGoal", "JointGoal"]
    assert (drawer[0].relation, drawer[0].target, drawer[0].precondition_of) == (
        "open",
        "white_cabinet_1_bottom_region",
        1,
    )
    assert drawer[2].relation == "close" and drawer[2].precondition_of is None
    assert [(s.relation, s.obj) for s in load_goal("libero_10/8").subgoals] == [
        ("turnon", "flat_stove_1"),
        ("on", "moka_pot_1"),
        ("on", "moka_pot_2"),
    ]
    assert load_goal("libero_goal/0").subgoals == (
        JointGoal("open", "wooden_cabinet_1_middle_region", "wooden_cabinet_1"),
    )
    microwave = load_goal("libero_10/9").subgoals
    assert isinstance(microwave[1], PlaceGoal) and microwave[0].fixture == "microwave_1"  # the door must be open


def test_goals_refuse_predicates_that_do_not_fit_the_fixture(tmp_path):
    from agentic_exec.task_goals import bddl_path

    path, _ = bddl_path("libero_goal/7")  # turn on the stove
    with open(path) as file:
        text = file.read()
    wrong = tmp_path / "wrong.bddl"
    wrong.write_text(text.replace("(Turnon flat_stove_1)", "(Turnon wooden_cabinet_1)"))
    with pytest.raises(GoalError, match=r"Turnon\(wooden_cabinet_1\).*door or drawer"):
        parse_goal("t", str(wrong))
    unknown = tmp_path / "unknown.bddl"
    unknown.write_text(text.replace("(Turnon flat_stove_1)", "(Open wine_rack_1)"))
    with pytest.raises(GoalError, match=r"Open\(wine_rack_1\).*not an articulated fixture"):
        parse_goal("t", str(unknown))
    other = tmp_path / "other.bddl"
    other.write_text(textwrap.dedent(text.replace("(Turnon flat_stove_1)", "(Up plate_1)")))
    with pytest.raises(GoalError, match=r"Up\(plate_1\).*supports"):
        parse_goal("t", str(other))


def test_joint_tests_mirror_libero_thresholds():
    scene = Scene(cabinet_state(middle=-0.145))
    middle = joint_states(scene.raw, "wooden_cabinet_1_middle_region", "wooden_cabinet_1", "wooden_cabinet")
    assert [joint.index for joint in middle] == [1]  # the region's own drawer
    assert relation_holds("open", middle) and not relation_holds("close", middle)
    assert not relation_holds("open", middle, margin=0.01)  # the expert pulls 1 cm further
    fixture = joint_states(scene.raw, "wooden_cabinet_1", "wooden_cabinet_1", "wooden_cabinet")
    assert len(fixture) == 3 and not relation_holds("close", fixture)  # Close needs every drawer in
    closed = joint_states(Scene(cabinet_state()).raw, "wooden_cabinet_1", "wooden_cabinet_1", "wooden_cabinet")
    assert not relation_holds("close", closed)  # LIBERO wants a wooden drawer pushed past 0
    pushed = joint_states(Scene(cabinet_state(0.004, 0.004)).raw, "wooden_cabinet_1_top_region", *CABINET)
    assert relation_holds("close", pushed)
    knob = joint_states(Scene(stove_state(0.6)).raw, "flat_stove_1", "flat_stove_1", "flat_stove")
    assert relation_holds("turnon", knob) and not relation_holds("turnoff", knob)


def test_pull_approaches_in_front_of_the_handle_with_preshaped_fingers():
    goal, scene = load_goal("libero_goal/0"), Scene(cabinet_state())
    handle = handle_center(cabinet_state())
    far = decide(percept([-0.2, 0.0, 1.17], 0.078), scene, goal, Plan(subgoal=0))
    assert far.phase is Phase.APPROACH and far.gripper == 1.0  # closing towards the handle's thickness
    assert far.tilt is not None and far.tilt[0] < -1.0  # leaning into the cabinet (-y), nearly level
    assert far.target[1] > handle[1] and far.target[2] > handle[2] + 0.05  # high, in front (+y)
    level = decide(percept(handle + [0.0, 0.03, 0.0], 0.023), scene, goal, Plan(subgoal=0))
    assert level.phase is Phase.DESCEND and np.allclose(level.target, handle)  # move in, level with it
    at = decide(percept(handle, 0.023), scene, goal, Plan(subgoal=0))
    assert at.phase is Phase.CLOSE and at.gripper == 1.0


def test_pull_holds_and_pulls_along_the_slide_then_lets_go_gently():
    goal = load_goal("libero_goal/0")
    state = cabinet_state(middle=-0.05)
    handle = handle_center(state)
    pulling = decide(percept(handle, 0.017), Scene(state), goal, Plan(subgoal=0))
    assert pulling.phase is Phase.PULL and pulling.gripper == 1.0
    assert pulling.target[1] > handle[1] + 0.03 and abs(pulling.target[0] - handle[0]) < 1e-6  # out along +y

    opened = cabinet_state(middle=-0.155)  # past LIBERO's -0.14 and the expert's margin
    handle = handle_center(opened)
    scene = Scene(opened)
    assert joint_goal_done(scene, goal, goal.subgoals[0])
    # Still holding the handle: not done for the expert, which opens a little, then lifts off.
    assert not joint_goal_done(scene, goal, goal.subgoals[0], with_margin=True, percept=percept(handle, 0.017))
    loosen = decide(percept(handle, 0.017), scene, goal, Plan(subgoal=0))
    assert loosen.phase is Phase.RELEASE and loosen.gripper == -1.0
    lift = decide(percept(handle, 0.03), scene, goal, Plan(subgoal=0))
    assert lift.phase is Phase.RETREAT and lift.gripper == 0.0 and lift.target[2] > handle[2] + 0.05
    assert joint_goal_done(
        scene, goal, goal.subgoals[0], with_margin=True, percept=percept(handle + [0, 0, 0.06], 0.03)
    )


def test_push_leans_into_the_drawer_and_pushes_it_shut():
    goal = load_goal("libero_10/3")
    state = cabinet_state(middle=-0.146)
    state = {k.replace("wooden_cabinet_1", "white_cabinet_1"): v for k, v in state.items()}
    # libero_10/3 uses the bottom drawer; turn the middle one into it for the test.
    state["white_cabinet_1_bottom_region/joint_index"] = f32([1])
    state.update({"akita_black_bowl_1/pos": f32([0.0, -0.1, 0.93]), "akita_black_bowl_1/quat": UPRIGHT})
    state["akita_black_bowl_1/bbox"] = f32([-0.05, -0.05, 0.0, 0.05, 0.05, 0.05])
    state["white_cabinet_1_bottom_region/pos"] = f32([0.023, -0.1, 1.02])
    state["white_cabinet_1_bottom_region/quat"] = UPRIGHT
    state["white_cabinet_1_bottom_region/size"] = f32([0.03, 0.076, 0.1])
    scene = Scene(state)
    box = state["white_cabinet_1/joint_handles"][1].astype(float)
    front = np.array([(box[0] + box[3]) / 2, box[4], (box[2] + box[5]) / 2])  # the face seen from +y
    close = Plan(subgoal=2)
    far = decide(percept([-0.2, 0.0, 1.2], 0.078), scene, goal, close)
    assert far.phase is Phase.APPROACH and far.gripper == 1.0 and far.tilt[0] < -0.3  # fingers lean towards -y
    ready = front + [0.0, 0.065, 0.0]
    push = decide(percept(ready, 0.0), scene, goal, close)
    assert push.phase is Phase.PUSH and push.target[1] < front[1] - 0.02  # drives the handle in (-y)


def test_turn_grasps_across_the_lever_and_turns_the_wrist():
    goal = load_goal("libero_goal/7")
    grasp = np.array([KNOB_AT[0] - 0.02, KNOB_AT[1], 0.955 - 0.02])  # 2 cm out along the lever (towards -x)
    reach = decide(percept(grasp + [0.0, 0.0, 0.1], 0.078), Scene(stove_state()), goal, Plan(subgoal=0))
    assert reach.phase is Phase.DESCEND and reach.gripper == -1.0
    assert reach.yaw == pytest.approx(0.0, abs=1e-6)  # lever along x: fingers close along y
    turning = decide(percept(grasp, 0.025), Scene(stove_state(0.2)), goal, Plan(subgoal=0))
    assert turning.phase is Phase.TURN and turning.yaw == pytest.approx(0.35)  # at most 0.35 rad a step
    done = decide(percept(grasp, 0.025), Scene(stove_state(0.9)), goal, Plan(subgoal=0))
    assert done.phase is Phase.RELEASE and done.gripper == -1.0


def test_noise_moves_the_handle_and_turns_the_axis():
    goal, scene = load_goal("libero_goal/0"), Scene(cabinet_state())
    handle = handle_center(cabinet_state())
    draw = NoiseDraw(grasp_offset=np.array([0.01, 0.0, 0.0]), grasp_yaw=0.2)
    clean = decide(percept(handle + [0.0, 0.03, 0.0], 0.023), scene, goal, Plan(subgoal=0))
    noisy = decide(percept(handle + [0.0, 0.03, 0.0], 0.023), scene, goal, Plan(subgoal=0, noise=draw))
    assert noisy.phase is not clean.phase or not np.allclose(noisy.target, clean.target)
    assert noisy.yaw == pytest.approx(clean.yaw + 0.2, abs=1e-6) or noisy.yaw == pytest.approx(clean.yaw + 0.2 - np.pi)


def test_open_precondition_is_pending_only_while_its_placement_is():
    goal = load_goal("libero_goal/3")  # open the top drawer and put the bowl inside
    assert isinstance(goal.subgoals[0], JointGoal) and goal.subgoals[0].precondition_of == 1
    state = cabinet_state()
    bowl = {"akita_black_bowl_1/quat": UPRIGHT, "akita_black_bowl_1/bbox": f32([-0.05, -0.05, 0.0, 0.05, 0.05, 0.05])}
    far = percept([-0.2, 0.0, 1.2], 0.078)
    on_table = Scene({**state, **bowl, "akita_black_bowl_1/pos": f32([-0.1, 0.1, 0.9])})
    assert active_subgoal(on_table, goal, far) == 0  # closed drawer: open it first
    inside = Scene({**state, **bowl, "akita_black_bowl_1/pos": f32([0.023, -0.255, 1.0])})
    assert active_subgoal(inside, goal, far) is None  # the bowl is in: nothing to reopen


def test_two_objects_on_one_region_get_side_by_side_slots():
    goal = load_goal("libero_10/8")  # both moka pots on the stove
    first, second = place_slot(goal, 1), place_slot(goal, 2)
    assert first[0] < 0 < second[0] and second[0] - first[0] == pytest.approx(0.09)
    assert np.allclose(place_slot(load_goal("libero_10/2"), 1), 0.0)  # one pot: the region's centre

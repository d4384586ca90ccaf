"""The critic's task-independent privileged vector on constructed scenes, with known answers:
the facts, the current subgoal's target relative to the hand and its goal, the nearest obstacle,
subgoal progress with preconditions, and the same size for every task."""

from __future__ import annotations

import numpy as np
import pytest

from agentic_exec.contract import OracleFacts
from agentic_exec.task_goals import JointGoal, PlaceGoal, TaskGoal
from sim_worker.critic import CRITIC_DIM, CRITIC_FIELDS, FAR_M, MAX_STEPS, critic_vector, offsets, start_poses

UPRIGHT = (0.0, 0.0, 0.0, 1.0)  # xyzw
ON_ITS_SIDE = (np.sin(np.pi / 4), 0.0, 0.0, np.cos(np.pi / 4))  # 90 degrees about x


def body(state: dict, name: str, pos, half, quat=UPRIGHT) -> None:
    state[f"{name}/pos"] = np.array(pos, dtype=np.float32)
    state[f"{name}/quat"] = np.array(quat, dtype=np.float32)
    state[f"{name}/bbox"] = np.array([-h for h in half] + list(half), dtype=np.float32)


def site(state: dict, name: str, pos, size) -> None:
    state[f"{name}/pos"] = np.array(pos, dtype=np.float32)
    state[f"{name}/quat"] = np.array(UPRIGHT, dtype=np.float32)
    state[f"{name}/size"] = np.array(size, dtype=np.float32)


def fields(vector: np.ndarray) -> dict[str, np.ndarray]:
    at = offsets()
    return {name: vector[at[name]] for name, _ in CRITIC_FIELDS}


def bowl_scene(bowl_pos=(0.1, 0.0, 0.9), quat=UPRIGHT) -> dict:
    state: dict = {}
    body(state, "bowl_1", bowl_pos, (0.05, 0.05, 0.02), quat)
    body(state, "plate_1", (0.3, 0.1, 0.9), (0.1, 0.1, 0.01))
    body(state, "cookies_1", (0.1, 0.3, 0.9), (0.02, 0.02, 0.02))
    body(state, "main_table", (0.0, 0.0, 0.4), (1.0, 1.0, 0.5))  # under the hand, but no obstacle
    return state


PLACE = TaskGoal(
    "test/0",
    "put the bowl on the plate",
    (PlaceGoal("on", "bowl_1", "plate_1", target_is_site=False),),
    {"bowl_1": "bowl", "plate_1": "plate", "cookies_1": "cookies", "main_table": "table"},
    frozenset({"main_table"}),
)
HAND = np.array([0.1, 0.2, 1.0])


def test_the_layout_is_one_fixed_size():
    assert CRITIC_DIM == sum(size for _, size in CRITIC_FIELDS) == 30
    at = offsets()
    assert at["contact"].start == 0 and at["obstacle_from_hand"].stop == CRITIC_DIM
    assert len({name for name, _ in CRITIC_FIELDS}) == len(CRITIC_FIELDS)


def test_a_pick_and_place_step_has_known_entries():
    start = start_poses(bowl_scene(bowl_pos=(0.1, 0.0, 0.88)))
    facts = OracleFacts(holding=True, misses=2, drops=1, contact_steps=80, still_steps=3, disturbed_steps=4)
    v = critic_vector(bowl_scene(), PLACE, facts, HAND, contact=True, elapsed=0.25, start=start)
    assert v.dtype == np.float32 and v.shape == (CRITIC_DIM,)
    f = fields(v)
    expect = {
        "contact": [1.0],
        "elapsed": [0.25],
        "holding": [1.0],
        "closed_empty": [0.0],
        "misses": [2.0],
        "drops": [1.0],
        "contact_steps": [MAX_STEPS],  # clipped
        "still_steps": [3.0],
        "disturbed_steps": [4.0],
        "progress": [0.0],
        "remaining": [1.0],
        "articulated": [0.0],
        "target_from_hand": [0.0, -0.2, -0.1],  # the bowl's box centre from the hand
        "target_distance": [np.sqrt(0.05)],
        "goal_from_target": [0.2, 0.1, 0.01],  # the centre of the plate's top face, from the bowl
        "goal_distance": [np.sqrt(0.04 + 0.01 + 0.0001)],
        "target_lift": [0.02],  # it started 2 cm lower
        "target_tilt": [0.0],
        # cookies' box (0.08-0.12, 0.28-0.32, 0.88-0.92): nearest point (0.1, 0.28, 0.92); the table is none
        "obstacle_distance": [0.08 * np.sqrt(2)],
        "obstacle_from_hand": [0.0, 0.08, -0.08],
    }
    for name, value in expect.items():
        np.testing.assert_allclose(f[name], value, atol=1e-6, err_msg=name)


def test_a_placed_object_is_progress_and_a_turned_one_tilts():
    placed = critic_vector(bowl_scene(bowl_pos=(0.3, 0.1, 0.93)), PLACE, OracleFacts(), HAND, False, 0.5)
    f = fields(placed)
    assert f["progress"] == 1.0 and f["remaining"] == 0.0
    np.testing.assert_allclose(f["goal_from_target"], [0.0, 0.0, -0.02], atol=1e-6)
    start = start_poses(bowl_scene())
    turned = fields(critic_vector(bowl_scene(quat=ON_ITS_SIDE), PLACE, OracleFacts(), HAND, False, 0.5, start))
    np.testing.assert_allclose(turned["target_tilt"], [1.0], atol=1e-6)
    # Measured against its own start: an object that rests on its side from the start has not tilted.
    still = critic_vector(bowl_scene(quat=ON_ITS_SIDE), PLACE, OracleFacts(), HAND, False, 0.5)
    np.testing.assert_allclose(fields(still)["target_tilt"], [0.0], atol=1e-6)


def drawer_scene(drawer: float, bowl_pos) -> dict:
    state: dict = {}
    body(state, "bowl_1", bowl_pos, (0.03, 0.03, 0.02))
    body(state, "cabinet_1", (0.0, 0.5, 1.0), (0.2, 0.2, 0.2))
    site(state, "cabinet_1_middle_region", (0.0, 0.4, 1.0), (0.1, 0.1, 0.05))
    state["cabinet_1/joints"] = np.array([drawer], dtype=np.float32)
    state["cabinet_1/joint_axes"] = np.array([[0.0, 1.0, 0.0]], dtype=np.float32)
    state["cabinet_1/joint_anchors"] = np.array([[0.0, 0.5, 1.0]], dtype=np.float32)
    state["cabinet_1/joint_hinge"] = np.zeros(1, dtype=np.float32)
    state["cabinet_1/joint_ranges"] = np.array([[-0.3, 0.02]], dtype=np.float32)
    state["cabinet_1/joint_parts"] = np.array([[-0.1, 0.2, 0.9, 0.1, 0.4, 1.1]], dtype=np.float32)
    state["cabinet_1/joint_handles"] = np.array([[-0.05, 0.18, 0.98, 0.05, 0.2, 1.02]], dtype=np.float32)
    state["cabinet_1_middle_region/joint_index"] = np.zeros(1, dtype=np.float32)
    return state


REGION = "cabinet_1_middle_region"
DRAWER = TaskGoal(
    "test/1",
    "put the bowl in the drawer and close it",
    (
        JointGoal("open", REGION, "cabinet_1", precondition_of=1),
        PlaceGoal("in", "bowl_1", REGION, target_is_site=True),
        JointGoal("close", REGION, "cabinet_1"),
    ),
    {"bowl_1": "bowl", "cabinet_1": "wooden_cabinet"},
    frozenset({"cabinet_1"}),
)
OUTSIDE, INSIDE = (0.4, 0.0, 0.9), (0.0, 0.4, 1.0)


@pytest.mark.parametrize(
    ("drawer", "bowl", "progress", "articulated", "goal_distance"),
    [
        (0.01, OUTSIDE, 0.0, 1.0, 0.15),  # closed: open it first, 15 cm to LIBERO's open threshold (-0.14)
        (-0.2, OUTSIDE, 1 / 3, 0.0, None),  # open: the placement is the current subgoal
        (-0.2, INSIDE, 2 / 3, 1.0, 0.2),  # placed, drawer open: close it, 20 cm to go
        (-0.05, INSIDE, 2 / 3, 1.0, 0.05),  # half shut with the bowl in: the Open it needed is no longer due
        (0.01, INSIDE, 1.0, 1.0, 0.0),  # all done: the last subgoal, nothing left
    ],
)
def test_articulated_subgoals_in_order_with_their_joint_distance(drawer, bowl, progress, articulated, goal_distance):
    hand = np.array([0.0, 0.0, 1.0])
    f = fields(critic_vector(drawer_scene(drawer, bowl), DRAWER, OracleFacts(), hand, False, 0.0))
    np.testing.assert_allclose(f["progress"], [progress], atol=1e-6)
    np.testing.assert_allclose(f["remaining"], [round(3 * (1 - progress))], atol=1e-6)
    assert f["articulated"] == articulated
    if articulated:
        np.testing.assert_allclose(f["target_from_hand"], [0.0, 0.19, 0.0], atol=1e-6)  # the handle's centre
        np.testing.assert_allclose(f["goal_from_target"], [0.0, 0.0, 0.0])
        np.testing.assert_allclose(f["goal_distance"], [goal_distance], atol=1e-6)
    else:
        np.testing.assert_allclose(f["goal_from_target"], np.subtract((0.0, 0.4, 1.0), bowl), atol=1e-6)
    # the cabinet is named by the goal, so nothing counts as an obstacle here
    assert f["obstacle_distance"] == FAR_M and not f["obstacle_from_hand"].any()


def test_without_a_goal_only_the_facts_are_filled():
    v = critic_vector({}, None, OracleFacts(fallen=True, obstacle_steps=2), HAND, True, 1.0)
    f = fields(v)
    assert f["fallen"] == 1.0 and f["obstacle_steps"] == 2.0 and f["contact"] == 1.0 and f["elapsed"] == 1.0
    assert f["obstacle_distance"] == FAR_M and v.shape == (CRITIC_DIM,)
    assert np.count_nonzero(v) == 5
    # a privileged state that lacks the goal's objects leaves the goal fields at their defaults too
    assert np.array_equal(critic_vector({}, PLACE, OracleFacts(fallen=True, obstacle_steps=2), HAND, True, 1.0), v)

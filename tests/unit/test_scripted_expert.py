"""Phase logic of the scripted expert on hand-built observations (no simulator).

The scene is libero_spatial task 0 reduced to its goal: a black bowl (rim grasp) on the
table and the plate it must go on. The goal itself is parsed from the installed BDDL file.
"""

from __future__ import annotations

import threading

import numpy as np
import pytest

from agentic_exec.observation import Observation
from agentic_exec.rotations import rotation_vector, yaw_rotation
from agentic_exec.scene import Scene, subgoal_satisfied
from agentic_exec.task_goals import load_goal
from services.action_server.backend import BackendError, create_backend
from services.backends.scripted.backend import ScriptedBackend
from services.backends.scripted.control import nearest_symmetric_yaw
from services.backends.scripted.grasps import GraspKind, choose_grasp_angle, grasp_kind, hand_clearance, plan_grasp
from services.backends.scripted.noise import PerceptionNoise
from services.backends.scripted.phases import Phase, Plan, decide

TASK = "libero_spatial/0"
TABLE = 0.90
BOWL_BBOX = np.array([-0.0535, -0.0535, 0.002, 0.0535, 0.0535, 0.052], dtype=np.float32)
PLATE_BBOX = np.array([-0.068, -0.068, -0.003, 0.068, 0.068, 0.016], dtype=np.float32)
UPRIGHT = np.array([0.0, 0.0, 0.0, 1.0], dtype=np.float32)  # xyzw
DOWN_XYZW = np.array([1.0, 0.0, 0.0, 0.0], dtype=np.float32)  # gripper pointing down
OPEN, HOLDING_RIM = 0.0785, 0.008
BOWL_AT = np.array([-0.06, 0.20, TABLE - 0.002])
PLATE_AT = np.array([0.10, 0.20, TABLE + 0.003])


def privileged(bowl_pos=BOWL_AT, plate_pos=PLATE_AT) -> dict[str, np.ndarray]:
    return {
        "akita_black_bowl_1/pos": np.asarray(bowl_pos, dtype=np.float32),
        "akita_black_bowl_1/quat": UPRIGHT,
        "akita_black_bowl_1/bbox": BOWL_BBOX,
        "plate_1/pos": np.asarray(plate_pos, dtype=np.float32),
        "plate_1/quat": UPRIGHT,
        "plate_1/bbox": PLATE_BBOX,
    }


def observation(eef, width, step, episode="e", bowl_pos=BOWL_AT, plate_pos=PLATE_AT) -> Observation:
    state = np.zeros(16, dtype=np.float32)
    state[0:3] = eef
    state[3:7] = DOWN_XYZW
    state[7:9] = [width / 2, -width / 2]
    return Observation(
        state=state, task_id=TASK, episode_id=episode, step=step, privileged=privileged(bowl_pos, plate_pos)
    )


def rim_grasp_point(bowl_pos=BOWL_AT) -> np.ndarray:
    """Where the expert grasps the bowl at noise 0 (the plate is far: the preferred -x side)."""
    scene = Scene(privileged(bowl_pos))
    bowl = scene.body("akita_black_bowl_1")
    angle = choose_grasp_angle(GraspKind.RIM, bowl, [scene.body("plate_1")])
    assert angle == pytest.approx(np.pi)
    return plan_grasp(GraspKind.RIM, bowl, angle).point


@pytest.fixture()
def expert() -> ScriptedBackend:
    backend = ScriptedBackend(noise=0.0)
    backend.reset("e", TASK, seed=1)
    return backend


def act(backend, obs):
    action = backend.infer(obs)
    assert action.shape == (1, 7) and action.dtype == np.float32
    assert np.all(np.abs(action) <= 1.0)
    return action[0], backend.debug_state(obs.episode_id)["phase"]


def test_goal_is_parsed_from_the_bddl_file():
    goal = load_goal(TASK)
    assert [(s.relation, s.obj, s.target, s.target_is_site) for s in goal.subgoals] == [
        ("on", "akita_black_bowl_1", "plate_1", False)
    ]
    assert grasp_kind(goal.categories["akita_black_bowl_1"]) is GraspKind.RIM
    basket = load_goal("libero_object/0").subgoals[0]
    assert (basket.relation, basket.target, basket.target_is_site) == ("in", "basket_1_contain_region", True)
    assert grasp_kind(load_goal("libero_object/0").categories["alphabet_soup_1"]) is GraspKind.BODY


def test_far_from_object_approaches_at_a_safe_height(expert):
    action, phase = act(expert, observation([-0.25, -0.05, 1.17], OPEN, 0))
    assert phase is Phase.APPROACH
    assert action[0] > 0 and action[1] > 0  # towards the bowl's rim in x and y
    assert action[6] == -1.0  # fingers open


def test_low_and_off_to_the_side_rises_before_moving(expert):
    action, phase = act(expert, observation([-0.30, -0.10, TABLE + 0.05], OPEN, 0))
    assert phase is Phase.APPROACH
    assert action[2] > 0.3 and abs(action[0]) < 1e-6 and abs(action[1]) < 1e-6


def test_above_the_grasp_with_open_gripper_descends(expert):
    grasp = rim_grasp_point()
    action, phase = act(expert, observation(grasp + [0.0, 0.0, 0.10], OPEN, 0))
    assert phase is Phase.DESCEND
    assert action[2] < -0.3 and action[6] == -1.0


def test_at_the_grasp_point_closes(expert):
    action, phase = act(expert, observation(rim_grasp_point() + [0.0, 0.0, 0.004], OPEN, 0))
    assert phase is Phase.CLOSE
    assert action[6] == 1.0


def test_fingers_closing_at_the_grasp_keep_closing(expert):
    grasp = rim_grasp_point()
    act(expert, observation(grasp, 0.05, 0))
    action, phase = act(expert, observation(grasp, 0.03, 1))  # width shrank since last step
    assert phase is Phase.CLOSE and action[6] == 1.0 and np.allclose(action[:3], 0.0)


def test_grasped_lifts_then_transports_to_the_target(expert):
    grasp = rim_grasp_point()
    act(expert, observation(grasp, HOLDING_RIM, 0))
    action, phase = act(expert, observation(grasp, HOLDING_RIM, 1))  # fingers still, bowl in hand
    assert phase is Phase.LIFT
    assert action[2] > 0.3 and abs(action[0]) < 1e-6 and action[6] == 1.0

    lifted = BOWL_AT + [0.0, 0.0, 0.10]  # bowl and hand 10 cm up, well above the plate
    action, phase = act(expert, observation(grasp + [0.0, 0.0, 0.10], HOLDING_RIM, 2, bowl_pos=lifted))
    assert phase is Phase.TRANSPORT
    assert action[0] > 0.5 and action[6] == 1.0  # towards the plate (+x)


def test_over_the_target_lowers_then_releases(expert):
    offset = rim_grasp_point() - BOWL_AT  # the hand keeps its place on the rim
    above = PLATE_AT + [0.0, 0.0, 0.06]
    act(expert, observation(above + offset, HOLDING_RIM, 0, bowl_pos=above))
    action, phase = act(expert, observation(above + offset, HOLDING_RIM, 1, bowl_pos=above))
    assert phase is Phase.LOWER and action[2] < 0 and action[6] == 1.0

    # 1 cm above the plate: low enough to let go, not yet resting on it.
    low = PLATE_AT + [0.0, 0.0, PLATE_BBOX[5] - BOWL_BBOX[2] + 0.01]
    action, phase = act(expert, observation(low + offset, HOLDING_RIM, 2, bowl_pos=low))
    assert phase is Phase.RELEASE and action[6] == -1.0 and np.allclose(action[:3], 0.0)

    # Resting on the plate while still held: the goal holds, so let go in place.
    resting = PLATE_AT + [0.0, 0.0, PLATE_BBOX[5] - BOWL_BBOX[2] + 0.002]
    action, phase = act(expert, observation(resting + offset, HOLDING_RIM, 3, bowl_pos=resting))
    assert phase is Phase.RELEASE and action[6] == -1.0 and np.allclose(action[:3], 0.0)


def test_closed_on_nothing_reopens(expert):
    action, phase = act(expert, observation([-0.25, -0.05, 1.0], 0.0, 0))
    assert phase is Phase.REOPEN and action[6] == -1.0


def test_rollback_replans_from_the_state_it_finds():
    backend = ScriptedBackend(noise=0.01)
    backend.reset("e", TASK, seed=3)
    grasp = rim_grasp_point()
    act(backend, observation(grasp, HOLDING_RIM, 0))
    _, phase = act(backend, observation(grasp, HOLDING_RIM, 1))
    assert phase is Phase.LIFT  # noise of 1 cm still finds the bowl in hand
    draw = backend.debug_state("e")["plan"].noise

    # Rolled back to an earlier pose: high above the table, fingers open, step number jumps.
    action, phase = act(backend, observation([-0.25, -0.05, 1.17], OPEN, 40))
    state = backend.debug_state("e")
    assert phase is Phase.APPROACH and action[6] == -1.0
    assert state["replans"] == 1
    assert not np.allclose(state["plan"].noise.grasp_offset, draw.grasp_offset)  # redrawn on re-plan


def test_achieved_goal_retreats():
    backend = ScriptedBackend(noise=0.0)
    backend.reset("e", TASK)
    on_plate = PLATE_AT + [0.0, 0.0, PLATE_BBOX[5] - BOWL_BBOX[2] + 0.001]
    scene = Scene(privileged(bowl_pos=on_plate))
    assert subgoal_satisfied(scene, load_goal(TASK).subgoals[0])
    action, phase = act(backend, observation(on_plate + [0.0, 0.0, 0.08], OPEN, 0, bowl_pos=on_plate))
    assert phase is Phase.RETREAT and action[2] > 0 and action[6] == -1.0


def test_grasps_per_object_kind():
    bowl = Scene(privileged()).body("akita_black_bowl_1")
    rim = plan_grasp(GraspKind.RIM, bowl, 0.0)  # the +x side of the rim
    assert rim.point[0] == pytest.approx(BOWL_AT[0] + 0.0485, abs=1e-6)  # on the wall, inside the outer radius
    assert rim.point[2] == pytest.approx(BOWL_AT[2] + BOWL_BBOX[5] - 0.015, abs=1e-6)  # below the rim top
    assert np.allclose(rim.closing_xy, [1.0, 0.0])  # fingers pinch the wall radially

    # A butter-like box turned 90 degrees about z: long side along world y, so the
    # fingers close along x, across its 4 cm.
    box_bbox = np.array([-0.038, -0.02, -0.009, 0.038, 0.02, 0.009], dtype=np.float32)
    turned = np.array([0.0, 0.0, np.sin(np.pi / 4), np.cos(np.pi / 4)], dtype=np.float32)
    box = Scene({"butter_1/pos": np.zeros(3, np.float32), "butter_1/quat": turned, "butter_1/bbox": box_bbox})
    body = plan_grasp(GraspKind.BODY, box.body("butter_1"))
    assert abs(body.closing_xy[0]) == pytest.approx(1.0, abs=1e-6) and body.width == pytest.approx(0.04, abs=1e-6)
    assert body.point[2] == pytest.approx(-0.009 + 0.011 + 0.003, abs=1e-6)  # flat: as low as the fingertips allow

    # A bottle 15 cm tall is held 3 cm below its top, not at its middle.
    tall = np.array([-0.018, -0.026, -0.073, 0.018, 0.026, 0.073], dtype=np.float32)
    bottle = Scene({"ketchup_1/pos": np.zeros(3, np.float32), "ketchup_1/quat": UPRIGHT, "ketchup_1/bbox": tall})
    assert plan_grasp(GraspKind.BODY, bottle.body("ketchup_1")).point[2] == pytest.approx(0.073 - 0.03, abs=1e-6)


def test_grasp_angle_avoids_a_tall_neighbour_and_the_robot_base():
    scene = Scene(
        {
            **privileged(),
            # a can standing 9 cm on the -x side of the bowl (the preferred side), taller than the rim
            "tomato_sauce_1/pos": np.array([BOWL_AT[0] - 0.09, BOWL_AT[1], TABLE], np.float32),
            "tomato_sauce_1/quat": UPRIGHT,
            "tomato_sauce_1/bbox": np.array([-0.031, -0.031, 0.0, 0.031, 0.031, 0.076], np.float32),
        }
    )
    bowl, can = scene.body("akita_black_bowl_1"), scene.body("tomato_sauce_1")
    assert hand_clearance(plan_grasp(GraspKind.RIM, bowl, np.pi), [can]) == 0.0
    angle = choose_grasp_angle(GraspKind.RIM, bowl, [can])
    sides = np.deg2rad(np.arange(-135, 181, 45))
    best = max(min(hand_clearance(plan_grasp(GraspKind.RIM, bowl, a), [can]), 0.03) for a in sides)
    assert angle != pytest.approx(np.pi)
    assert min(hand_clearance(plan_grasp(GraspKind.RIM, bowl, angle), [can]), 0.03) == pytest.approx(best)

    # Nothing in the way, but the robot base 45 cm behind the bowl: not the -x side, which
    # would fold the arm onto itself.
    base = np.array([BOWL_AT[0] - 0.45, BOWL_AT[1], TABLE])
    assert choose_grasp_angle(GraspKind.RIM, bowl, [], robot_base=base) == pytest.approx(np.pi / 2)


def test_noise_draws_are_seeded_and_scaled():
    first = PerceptionNoise(0.01, np.random.default_rng(7)).draw()
    again = PerceptionNoise(0.01, np.random.default_rng(7)).draw()
    other = PerceptionNoise(0.01, np.random.default_rng(8)).draw()
    assert np.allclose(first.grasp_offset, again.grasp_offset)
    assert not np.allclose(first.grasp_offset, other.grasp_offset)
    draws = [PerceptionNoise(0.02, np.random.default_rng(s)).draw().place_offset for s in range(400)]
    assert 0.015 < np.std(draws) < 0.025
    assert np.allclose(PerceptionNoise(0.0, np.random.default_rng(0)).draw().grasp_offset, 0.0)


def test_decide_is_pure():
    scene = Scene(privileged())
    goal = load_goal(TASK)
    from services.backends.scripted.phases import Percept

    percept = Percept(np.array([-0.25, -0.05, 1.17]), np.diag([1.0, -1.0, -1.0]), OPEN)
    first = decide(percept, scene, goal, Plan(subgoal=0, grasp_angle=np.pi))
    second = decide(percept, scene, goal, Plan(subgoal=0, grasp_angle=np.pi))
    assert first.phase is second.phase is Phase.APPROACH
    assert np.allclose(first.target, second.target)


def test_unsupported_task_fails_in_reset_naming_what_is_supported():
    backend = ScriptedBackend()
    backend.reset("e", "libero_goal/0")  # "open the middle drawer of the cabinet": supported since Open is
    with pytest.raises(BackendError, match="libero_goal has tasks 0-9; got 10"):
        backend.reset("e", "libero_goal/10")
    with pytest.raises(BackendError, match="not '<suite>/<index>'"):
        backend.reset("e", "spatial-zero")
    with pytest.raises(BackendError, match="unknown suite 'libero_nothing'; choose one of libero_spatial"):
        backend.reset("e", "libero_nothing/0")


def test_infer_for_an_unknown_episode_is_refused(expert):
    with pytest.raises(BackendError, match="unknown episode 'never-reset'"):
        expert.infer(observation([0.0, 0.0, 1.0], OPEN, 0, episode="never-reset"))


def test_infer_without_privileged_state_is_refused(expert):
    obs = observation([0.0, 0.0, 1.0], OPEN, 0)
    obs.privileged = {}
    with pytest.raises(BackendError, match="requires privileged state"):
        expert.infer(obs)


def test_metadata_and_registry():
    backend = create_backend("scripted", noise=0.02, chunk_size=2)
    meta = backend.metadata()
    assert meta.backend == "scripted" and meta.requires_privileged_state and meta.chunk_size == 2
    assert "privileged" in meta.description and "visuomotor" in meta.description
    assert meta.settings["noise"] == "0.02"
    backend.reset("e", TASK)
    assert backend.infer(observation([-0.25, -0.05, 1.17], OPEN, 0)).shape == (2, 7)
    with pytest.raises(BackendError, match="noise"):
        ScriptedBackend(noise=-1.0)


def test_episodes_are_independent_across_threads():
    backend = ScriptedBackend(noise=0.0)
    errors, phases = [], {}

    def run(name: str, eef) -> None:
        try:
            backend.reset(name, TASK, seed=0)
            for step in range(20):
                backend.infer(observation(eef, OPEN, step, episode=name))
            phases[name] = backend.debug_state(name)["phase"]
        except Exception as error:  # noqa: BLE001 - collected and re-raised below
            errors.append(error)

    far, above = [-0.25, -0.05, 1.17], rim_grasp_point() + [0.0, 0.0, 0.10]
    threads = [threading.Thread(target=run, args=(f"ep{k}", far if k % 2 else above)) for k in range(8)]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join()
    assert not errors
    assert {phases[f"ep{k}"] for k in range(1, 8, 2)} == {Phase.APPROACH}
    assert {phases[f"ep{k}"] for k in range(0, 8, 2)} == {Phase.DESCEND}


def test_wrist_turn_picks_the_reachable_symmetric_yaw():
    # Closing along x needs yaw +-pi/2; from yaw 0 the nearer is either, but with joint 7
    # at 2.5 rad only turning by +pi/2 (joint 7 -> 0.93) stays inside its range.
    assert nearest_symmetric_yaw(-np.pi / 2, 0.0, wrist=2.5) == pytest.approx(np.pi / 2)
    assert nearest_symmetric_yaw(np.pi / 2, 0.0, wrist=-2.5) == pytest.approx(-np.pi / 2)
    assert nearest_symmetric_yaw(0.3 + np.pi, 0.0, wrist=0.0) == pytest.approx(0.3)


def test_rotation_helpers_round_trip():
    for yaw in (-1.2, 0.0, 0.7):
        vector = rotation_vector(yaw_rotation(yaw))
        assert np.allclose(vector, [0.0, 0.0, yaw], atol=1e-9)

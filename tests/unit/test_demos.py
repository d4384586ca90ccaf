"""Demonstration files: our writer and reader round-trip; a file in LIBERO's exact layout (as
LIBERO's scripts/create_dataset.py writes it) loads through the same reader; observation keys
come from one function."""

from __future__ import annotations

import json

import h5py
import numpy as np
import pytest

from agentic_exec.demos import (
    PROPRIO_KEYS,
    DemoError,
    demo_observation,
    load_demos,
    merge_demos,
    observation_matrix,
    observation_vector,
    save_demos,
)
from agentic_exec.rotations import quat2axisangle
from tests.fakes import scene_demo, scene_observation


def test_demo_observation_has_libero_keys_and_object_poses_only():
    obs = scene_observation()
    features = demo_observation(obs)
    assert set(features) == {*PROPRIO_KEYS, "ee_states", "bowl_1_pos", "bowl_1_quat"}
    np.testing.assert_allclose(features["ee_ori"], quat2axisangle(obs.part("eef_quat_xyzw")), rtol=1e-6)
    np.testing.assert_array_equal(features["ee_states"], np.concatenate([features["ee_pos"], features["ee_ori"]]))
    np.testing.assert_array_equal(features["joint_states"], obs.part("joint_pos"))
    keys = ["ee_pos", "bowl_1_pos"]
    np.testing.assert_array_equal(observation_vector(features, keys), np.r_[obs.part("eef_pos"), 0.1, 0.2, 0.9])
    with pytest.raises(KeyError, match="cookies_1_pos"):
        observation_vector(features, ["cookies_1_pos"])


def test_a_relative_position_is_computed_from_the_bodys_and_the_grippers():
    features = demo_observation(scene_observation())
    rel = observation_vector(features, ["bowl_1_pos_rel"])
    np.testing.assert_array_equal(rel, features["bowl_1_pos"] - features["ee_pos"])
    assert "bowl_1_pos_rel" not in features  # computed where it is read, never stored
    with pytest.raises(KeyError, match="cookies_1_pos_rel"):
        observation_vector(features, ["cookies_1_pos_rel"])
    demo = scene_demo(6, shift=0.2)
    keys = ["ee_pos", "bowl_1_pos_rel", "bowl_1_quat"]
    rows = [observation_vector({k: v[t] for k, v in demo.obs.items()}, keys) for t in range(6)]
    np.testing.assert_array_equal(observation_matrix(demo, keys), np.stack(rows))


def test_our_files_round_trip(tmp_path):
    demos = [scene_demo(12), scene_demo(9, shift=0.3)]
    attrs = {"env_args": {"type": 1, "env_name": "X"}, "problem_info": {"problem_name": "p"}, "bddl_file_name": "f"}
    path = save_demos(tmp_path / "d.hdf5", demos, attrs, mask={"train": ["demo_0"], "valid": ["demo_1"]})
    loaded = load_demos(path)
    assert [d.name for d in loaded.demos] == ["demo_0", "demo_1"]
    assert loaded.attrs["total"] == 21 and loaded.attrs["num_demos"] == 2
    assert loaded.attrs["env_args"] == attrs["env_args"] and loaded.attrs["problem_info"] == {"problem_name": "p"}
    assert loaded.mask == {"train": ["demo_0"], "valid": ["demo_1"]}
    for before, after in zip(demos, loaded.demos, strict=True):
        np.testing.assert_array_equal(before.actions, after.actions)
        np.testing.assert_array_equal(before.states, after.states)
        assert set(after.obs) == set(before.obs)
        for key in before.obs:
            np.testing.assert_array_equal(before.obs[key], after.obs[key])
        assert after.attrs["num_samples"] == len(before) and after.attrs["seed"] == before.attrs["seed"]
        assert after.dones[-1] == 1 and after.dones[:-1].sum() == 0 and after.rewards[-1] == 1
    assert loaded.default_policy_keys() == [*PROPRIO_KEYS, "bowl_1_pos", "bowl_1_quat"]
    assert loaded.default_policy_keys(relative=True) == [*PROPRIO_KEYS, "bowl_1_pos_rel", "bowl_1_quat"]
    assert observation_matrix(loaded.demos[1], loaded.default_policy_keys()).shape == (9, 15 + 7)
    with h5py.File(path) as f:  # the layout itself, as LIBERO's loaders index it
        assert f["data/demo_1/obs/ee_pos"].shape == (9, 3) and f["data/demo_1"].attrs["num_samples"] == 9
        assert json.loads(f["data"].attrs["env_args"])["env_name"] == "X"
    assert load_demos(path, demos=["demo_1"]).demos[0].name == "demo_1"


def write_libero_file(path, lengths=(7, 5, 6), size=8):
    """A file laid out exactly as LIBERO's scripts/create_dataset.py writes its datasets."""
    rng = np.random.default_rng(0)
    with h5py.File(path, "w") as f:
        grp = f.create_group("data")
        grp.attrs["env_name"] = "Libero_Tabletop_Manipulation"
        grp.attrs["problem_info"] = json.dumps(
            {"problem_name": "libero_tabletop_manipulation", "domain_name": "robosuite", "language_instruction": "x"}
        )
        grp.attrs["macros_image_convention"] = "opengl"
        grp.attrs["bddl_file_name"] = "libero/bddl_files/libero_spatial/task.bddl"
        grp.attrs["bddl_file_content"] = "(define (problem LIBERO_Tabletop_Manipulation))"
        grp.attrs["env_args"] = json.dumps({"type": 1, "env_name": "Libero_Tabletop_Manipulation", "env_kwargs": {}})
        # LIBERO names demos demo_0 ... demo_49; natural order matters from demo_10 on.
        for name, n in zip(("demo_0", "demo_10", "demo_2"), lengths, strict=True):
            ep = grp.create_group(name)
            obs = ep.create_group("obs")
            ee_states = rng.normal(size=(n, 6))
            obs.create_dataset("gripper_states", data=rng.normal(size=(n, 2)))
            obs.create_dataset("joint_states", data=rng.normal(size=(n, 7)))
            obs.create_dataset("ee_states", data=ee_states)
            obs.create_dataset("ee_pos", data=ee_states[:, :3])
            obs.create_dataset("ee_ori", data=ee_states[:, 3:])
            obs.create_dataset("agentview_rgb", data=rng.integers(0, 255, (n, size, size, 3), dtype=np.uint8))
            obs.create_dataset("eye_in_hand_rgb", data=rng.integers(0, 255, (n, size, size, 3), dtype=np.uint8))
            obs.create_dataset("agentview_depth", data=rng.uniform(size=(n, size, size, 1)).astype(np.float32))
            ep.create_dataset("actions", data=rng.uniform(-1, 1, (n, 7)))
            ep.create_dataset("states", data=rng.normal(size=(n, 40)))
            ep.create_dataset("robot_states", data=rng.normal(size=(n, 9)))
            dones = np.zeros(n, dtype=np.uint8)
            dones[-1] = 1
            ep.create_dataset("rewards", data=dones.copy())
            ep.create_dataset("dones", data=dones)
            ep.attrs["num_samples"] = n
            ep.attrs["model_file"] = "<mujoco/>"
            ep.attrs["init_state"] = rng.normal(size=40)
        grp.attrs["num_demos"] = 3
        grp.attrs["total"] = sum(lengths)
    return path


def test_a_libero_dataset_loads_through_the_same_reader(tmp_path):
    path = write_libero_file(tmp_path / "task_demo.hdf5")
    loaded = load_demos(path)
    assert [d.name for d in loaded.demos] == ["demo_0", "demo_2", "demo_10"]
    assert [len(d) for d in loaded.demos] == [7, 6, 5]
    assert loaded.attrs["problem_info"]["problem_name"] == "libero_tabletop_manipulation"
    assert loaded.attrs["env_args"]["type"] == 1 and loaded.attrs["total"] == 18
    first = loaded.demos[0]
    assert (
        "agentview_rgb" not in first.obs
        and "agentview_depth" not in first.obs
        and first.actions.dtype == np.float32
        and first.states.shape == (7, 40)
    )
    assert first.attrs["init_state"].shape == (40,) and first.attrs["model_file"] == "<mujoco/>"
    # No object poses in LIBERO's files: a policy on them sees proprioception only.
    assert loaded.default_policy_keys() == list(PROPRIO_KEYS)
    assert observation_matrix(first, loaded.default_policy_keys()).shape == (7, 15)
    with_images = load_demos(path, images=True)
    assert with_images.demos[0].obs["agentview_rgb"].shape == (7, 8, 8, 3)
    assert with_images.obs_keys == loaded.obs_keys  # images are never low-dimensional keys


def test_unreadable_files_are_clear_errors(tmp_path):
    with pytest.raises(DemoError, match="no demonstration file"):
        load_demos(tmp_path / "missing.hdf5")
    (tmp_path / "text.hdf5").write_text("not hdf5")
    with pytest.raises(DemoError, match="not an HDF5 file"):
        load_demos(tmp_path / "text.hdf5")
    with h5py.File(tmp_path / "other.hdf5", "w") as f:
        f.create_dataset("x", data=[1])
    with pytest.raises(DemoError, match="no 'data' group"):
        load_demos(tmp_path / "other.hdf5")
    with h5py.File(tmp_path / "empty.hdf5", "w") as f:
        f.create_group("data")
    with pytest.raises(DemoError, match="no demonstrations"):
        load_demos(tmp_path / "empty.hdf5")


def test_files_of_one_task_merge_and_files_of_two_tasks_do_not(tmp_path):
    task = {"problem_info": {"problem_name": "p", "language_instruction": "put the bowl on the plate"}}
    clean = load_demos(save_demos(tmp_path / "clean.hdf5", [scene_demo(5), scene_demo(6)], task))
    pushed = load_demos(save_demos(tmp_path / "pushed.hdf5", [scene_demo(7, shift=0.2)], task))
    merged = merge_demos([clean, pushed])
    assert [d.name for d in merged.demos] == ["clean/demo_0", "clean/demo_1", "pushed/demo_0"]
    np.testing.assert_array_equal(merged.demos[2].actions, pushed.demos[0].actions)
    assert merged.attrs == clean.attrs and merge_demos([clean]) is clean
    other = {"problem_info": {"problem_name": "p", "language_instruction": "open the drawer"}}
    elsewhere = load_demos(save_demos(tmp_path / "other.hdf5", [scene_demo(5)], other))
    with pytest.raises(DemoError, match="different tasks"):
        merge_demos([clean, elsewhere])

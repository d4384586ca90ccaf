"""The Diffusion Policy: network shapes, normalisation, training windows, a tiny training run,
checkpoints, and the `diffusion` backend's observation history and errors."""

from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np
import pytest
import torch

from agentic_exec.demos import DemoError, demo_observation, load_demos, save_demos
from services.action_server.backend import BackendError, create_backend
from services.backends.diffusion.network import ConditionalUnet1D, UNetConfig, parameter_count
from services.backends.diffusion.policy import (
    CheckpointError,
    DiffusionPolicy,
    MinMaxNormalizer,
    load_policy,
    save_policy,
)
from services.backends.diffusion.settings import DiffusionConfig, TrainPolicyConfig
from services.backends.diffusion.train import WindowSampler, train_policy
from tests.fakes import scene_demo, scene_observation

TINY = {"channels": (16, 32), "step_embed_dim": 16, "kernel_size": 3}


def tiny_policy(obs_dim=5, **kw) -> DiffusionPolicy:
    cfg = DiffusionConfig(obs_keys=["x"], obs_dim=obs_dim, **{**TINY, **kw})
    return DiffusionPolicy(
        cfg, MinMaxNormalizer(np.zeros(obs_dim), np.ones(obs_dim)), MinMaxNormalizer(-np.ones(7), np.ones(7))
    )


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    """A tiny policy trained for a few steps on two synthetic demonstrations, one per file (as
    `train-policy --demos A --demos B` gives them)."""
    from agentic_exec.cli import build_parser
    from agentic_exec.settings_cli import model_overrides

    root = tmp_path_factory.mktemp("dp")
    attrs = {"agentic_exec": {"task_id": "libero_spatial/0"}}
    paths = [save_demos(root / "clean.hdf5", [scene_demo(30)], attrs)]
    paths.append(save_demos(root / "pushed.hdf5", [scene_demo(26, shift=0.2)], attrs))
    command = ["train-policy", "diffusion", "--demos", str(paths[0]), "--demos", str(paths[1]), "--out", "unused"]
    args = build_parser().parse_args(command)
    cfg = TrainPolicyConfig(
        demos=model_overrides(args, TrainPolicyConfig)["demos"],
        out=root / "policy",
        steps=150,
        batch_size=64,
        warmup_steps=5,
        lr=3e-3,
        **TINY,
        save_every_s=1e9,
        threads=1,
    )
    return train_policy(cfg, progress=False), cfg


@pytest.mark.parametrize("channels,horizon", [((64, 128, 256), 16), ((8, 16), 16), ((8, 16, 32), 8)])
def test_unet_maps_a_noisy_sequence_to_the_same_shape(channels, horizon):
    net = ConditionalUnet1D(UNetConfig(action_dim=7, cond_dim=10, channels=channels, step_embed_dim=32))
    x = torch.randn(3, horizon, 7)
    out = net(x, torch.tensor([0, 5, 99]), torch.randn(3, 10))
    assert out.shape == (3, horizon, 7)
    assert net(x[:1], 7, torch.randn(1, 10)).shape == (1, horizon, 7)  # a scalar timestep
    assert parameter_count(net) > 0


def test_config_refuses_horizons_the_unet_cannot_halve():
    with pytest.raises(ValueError, match="divisible by 4"):
        DiffusionConfig(obs_keys=["x"], obs_dim=3, pred_horizon=6, action_horizon=4)
    with pytest.raises(ValueError, match="action_horizon"):
        DiffusionConfig(obs_keys=["x"], obs_dim=3, pred_horizon=8, action_horizon=12)


def test_min_max_normalisation_round_trips_and_maps_constants_to_zero():
    data = np.array([[0.0, 5.0, -2.0], [1.0, 5.0, 2.0], [0.5, 5.0, 0.0]], np.float32)
    norm = MinMaxNormalizer.fit(data)
    y = norm.normalize(data)
    np.testing.assert_allclose(y[:, 0], [-1, 1, 0], atol=1e-6)
    np.testing.assert_allclose(y[:, 1], 0, atol=1e-6)
    np.testing.assert_allclose(norm.unnormalize(y), data, atol=1e-6)
    t = torch.from_numpy(data)
    torch.testing.assert_close(norm.unnormalize(norm.normalize(t)), t)


def test_windows_pad_observations_at_the_start_and_actions_at_the_end(tmp_path):
    demo = scene_demo(20)
    save_demos(tmp_path / "d.hdf5", [demo], {})
    from agentic_exec.demos import load_demos

    demos = load_demos(tmp_path / "d.hdf5")
    cfg = DiffusionConfig(obs_keys=["ee_pos"], obs_dim=3, obs_stride=8, pred_horizon=16, action_horizon=8)
    sampler = WindowSampler(demos, ["ee_pos"], cfg)
    assert len(sampler) == 20 - 8 + 1
    obs, actions = sampler.gather(np.array([0, 10, 12]))
    ee = demo.obs["ee_pos"]
    np.testing.assert_array_equal(obs[0].numpy(), ee[[0, 0]])  # t=0: the first twice
    np.testing.assert_array_equal(obs[1].numpy(), ee[[2, 10]])  # t=10: t-8 and t
    np.testing.assert_array_equal(actions[1].numpy(), demo.actions[np.minimum(np.arange(10, 26), 19)])
    np.testing.assert_array_equal(actions[2, -1].numpy(), demo.actions[-1])
    # a restart window: the current observation in both slots, the same actions
    restarted, same = sampler.gather(np.array([0, 10, 12]), np.array([False, True, False]))
    np.testing.assert_array_equal(restarted[1].numpy(), ee[[10, 10]])
    np.testing.assert_array_equal(restarted[[0, 2]].numpy(), obs[[0, 2]].numpy())
    np.testing.assert_array_equal(same.numpy(), actions.numpy())


def test_a_tiny_training_run_lowers_the_loss_and_writes_a_checkpoint(trained):
    summary, cfg = trained
    losses = [json.loads(line)["loss"] for line in (cfg.out / "losses.jsonl").read_text().splitlines()]
    assert len(losses) == 150 and summary["steps"] == 150
    assert np.mean(losses[-20:]) < 0.8 * np.mean(losses[:20])
    for name in ("config.json", "model.safetensors", "loss_curve.png", "train_summary.json"):
        assert (cfg.out / name).is_file()
    header = json.loads((cfg.out / "config.json").read_text())
    assert header["policy"]["obs_keys"][:4] == ["ee_pos", "ee_ori", "gripper_states", "joint_states"]
    assert header["notes"]["task_id"] == "libero_spatial/0" and header["notes"]["steps_done"] == 150
    assert summary["demonstrations"] == 2 and [Path(p).name for p in header["notes"]["demos"]] == [
        "clean.hdf5",
        "pushed.hdf5",
    ]


def test_checkpoints_load_to_the_same_samples(tmp_path):
    policy = tiny_policy()
    save_policy(policy, tmp_path / "ckpt")
    loaded, header = load_policy(tmp_path / "ckpt")
    assert loaded.config == policy.config and header["format_version"] == 1
    obs = np.random.default_rng(0).uniform(size=(2, 2, 5))
    a = policy.sample(obs, generator=torch.Generator().manual_seed(1))
    b = loaded.sample(obs, generator=torch.Generator().manual_seed(1))
    np.testing.assert_allclose(a, b, atol=1e-6)
    assert a.shape == (2, 16, 7)
    assert load_policy(tmp_path / "ckpt" / "model.safetensors")[0].config == policy.config


def test_bad_checkpoints_are_clear_errors(tmp_path):
    with pytest.raises(CheckpointError, match="no diffusion policy checkpoint"):
        load_policy(tmp_path / "missing")
    (tmp_path / "empty").mkdir()
    with pytest.raises(CheckpointError, match="needs config.json and model.safetensors"):
        load_policy(tmp_path / "empty")
    save_policy(tiny_policy(), tmp_path / "ok")
    (tmp_path / "ok" / "model.safetensors").write_bytes(b"garbage")
    with pytest.raises(CheckpointError, match="not a safetensors file"):
        load_policy(tmp_path / "ok")
    save_policy(tiny_policy(), tmp_path / "other")
    header = json.loads((tmp_path / "other" / "config.json").read_text())
    header["policy"]["obs_dim"] = 6
    (tmp_path / "other" / "config.json").write_text(json.dumps(header))
    with pytest.raises(CheckpointError, match="normaliser sizes"):
        load_policy(tmp_path / "other")
    (tmp_path / "other" / "config.json").write_text('{"format": "something else"}')
    with pytest.raises(CheckpointError, match="not a diffusion policy config"):
        load_policy(tmp_path / "other")


def test_backend_refuses_missing_and_bad_checkpoints(tmp_path):
    with pytest.raises(BackendError, match="needs --option checkpoint"):
        create_backend("diffusion")
    with pytest.raises(BackendError, match="no diffusion policy checkpoint"):
        create_backend("diffusion", checkpoint=str(tmp_path / "nothing"))


def test_each_checkpoint_has_its_own_policy_name_and_reference_libraries(trained, tmp_path):
    """The supervisor keys reference libraries on the policy's name: the same weights anywhere give
    the same name (also after the gRPC metadata round trip), other weights or another DDIM step
    count another one."""
    import shutil

    from agentic_exec.method.references import library_filename
    from services.action_server.metadata import metadata_from_proto, metadata_to_proto

    _, cfg = trained
    meta = create_backend("diffusion", checkpoint=str(cfg.out)).metadata()
    assert meta.backend == "diffusion" and re.fullmatch(r"diffusion-[0-9a-f]{8}", meta.policy_name)
    moved = shutil.copytree(cfg.out, tmp_path / "elsewhere")
    assert create_backend("diffusion", checkpoint=str(moved)).metadata().policy_name == meta.policy_name
    assert metadata_from_proto(metadata_to_proto(meta)).policy_name == meta.policy_name
    assert create_backend("diffusion", checkpoint=str(cfg.out), inference_steps=5).metadata().policy_name != (
        meta.policy_name
    )
    save_policy(tiny_policy(obs_dim=22), tmp_path / "other")
    other = create_backend("diffusion", checkpoint=str(tmp_path / "other")).metadata().policy_name
    assert other != meta.policy_name
    assert library_filename(other, "libero_object", 3) == f"{other}__libero_object__task03.npz"
    assert create_backend("scripted").metadata().policy_name == "scripted"  # no weights, its name alone


def test_serve_with_a_bad_checkpoint_prints_one_line_and_exits_2(tmp_path, capsys):
    from agentic_exec.cli import main

    assert main(["serve", "--backend", "diffusion", "--port", "0", "--option", f"checkpoint={tmp_path}/x"]) == 2
    err = capsys.readouterr().err
    assert "no diffusion policy checkpoint" in err and "Traceback" not in err


def test_backend_serves_chunks_conditioned_on_the_training_windows(trained, monkeypatch):
    summary, cfg = trained
    backend = create_backend("diffusion", checkpoint=str(cfg.out))
    meta = backend.metadata()
    assert meta.chunk_size == 8 and meta.requires_privileged_state
    assert (
        meta.settings["obs_keys"].split(",") == summary["obs_keys"] and meta.settings["task_id"] == "libero_spatial/0"
    )
    with pytest.raises(BackendError, match="unknown episode"):
        backend.infer(scene_observation())
    with pytest.raises(BackendError, match="trained on libero_spatial/0"):
        backend.reset("e", "libero_object/0")
    backend.reset("e", "libero_spatial/0", seed=3)
    seen = []
    real_sample = backend.policy.sample
    monkeypatch.setattr(
        backend.policy,
        "sample",
        lambda obs, generator=None, **kw: seen.append(obs) or real_sample(obs, generator, **kw),
    )
    # The worker asks at steps 0, 8, 16: the backend must condition as training windows do.
    demo = scene_demo(30)
    for step in (0, 8, 16):
        actions = backend.infer(scene_observation(step, 0.1 + step / 100))
        assert actions.shape == (8, 7) and actions.dtype == np.float32 and np.abs(actions).max() <= 1
    keys = summary["obs_keys"]
    rows = np.stack([np.concatenate([demo.obs[k][t].reshape(-1) for k in keys]) for t in range(30)])
    np.testing.assert_allclose(seen[0][0], rows[[0, 0]], atol=1e-6)
    np.testing.assert_allclose(seen[1][0], rows[[0, 8]], atol=1e-6)
    np.testing.assert_allclose(seen[2][0], rows[[8, 16]], atol=1e-6)
    bare = scene_observation(24)
    bare.privileged = {}
    with pytest.raises(BackendError, match="privileged is empty"):
        backend.infer(bare)


def test_demo_observation_is_what_the_backend_reads():
    # One function for recording and serving: the backend has no observation code of its own.
    import inspect

    from services.backends.diffusion import backend

    assert backend.demo_observation is demo_observation
    assert "privileged[" not in inspect.getsource(backend)


def test_rollout_with_a_bad_checkpoint_is_one_line_too(tmp_path, capsys):
    from agentic_exec.cli import main

    args = ["rollout", "--backend", "diffusion", "--option", f"checkpoint={tmp_path}/x", "--tasks", "0"]
    assert main([*args, "--episodes", "1", "--workers", "0", "--run-dir", str(tmp_path / "run")]) == 2
    err = capsys.readouterr().err
    assert "no diffusion policy checkpoint" in err and "Traceback" not in err


def test_a_policy_library_serves_each_task_with_its_own_checkpoint(tmp_path):
    # One action server for a suite: a directory of train-policy outputs, one per task.
    from agentic_exec.demos import observation_vector

    row = demo_observation(scene_observation())
    policies = {}
    for name, task, keys in (
        ("spatial0", "libero_spatial/0", ["ee_pos"]),
        ("object0", "libero_object/0", ["ee_pos", "gripper_states"]),
    ):
        dim = observation_vector(row, keys).size
        cfg = DiffusionConfig(obs_keys=keys, obs_dim=dim, **TINY)
        policies[task] = DiffusionPolicy(
            cfg, MinMaxNormalizer(-np.ones(dim), np.ones(dim)), MinMaxNormalizer(-np.ones(7), np.ones(7))
        )
        save_policy(policies[task], tmp_path / "lib" / name, {"task_id": task})
    (tmp_path / "lib" / "notes").mkdir()  # a directory without config.json is not a checkpoint
    backend = create_backend("diffusion", checkpoint=str(tmp_path / "lib"))
    meta = backend.metadata()
    assert meta.chunk_size == 8 and backend.policy is None and not meta.requires_privileged_state
    assert meta.settings["tasks"] == "libero_object/0,libero_spatial/0"
    assert meta.settings["obs_keys[libero_object/0]"] == "ee_pos,gripper_states"
    for episode, (task, policy) in zip("ab", policies.items(), strict=True):
        backend.reset(episode, task, seed=4)
        obs = scene_observation()
        obs.episode_id, obs.task_id = episode, task
        actions = backend.infer(obs)
        vector = observation_vector(row, policy.config.obs_keys)
        expected = policy.sample(np.stack([vector, vector])[None], generator=torch.Generator().manual_seed(4))[0]
        np.testing.assert_allclose(actions, np.clip(expected[:8], -1, 1), atol=1e-5)
    with pytest.raises(BackendError, match="has no policy for 'libero_goal/0'"):
        backend.reset("c", "libero_goal/0")


def test_a_library_refuses_two_policies_for_one_task_and_checkpoints_without_a_task(tmp_path):
    save_policy(tiny_policy(), tmp_path / "dup" / "a", {"task_id": "libero_spatial/0"})
    save_policy(tiny_policy(), tmp_path / "dup" / "b", {"task_id": "libero_spatial/0"})
    with pytest.raises(BackendError, match="two policies for libero_spatial/0"):
        create_backend("diffusion", checkpoint=str(tmp_path / "dup"))
    save_policy(tiny_policy(), tmp_path / "anon" / "a", {"task_id": "libero_spatial/0"})
    save_policy(tiny_policy(), tmp_path / "anon" / "b")
    with pytest.raises(BackendError, match="names no task_id"):
        create_backend("diffusion", checkpoint=str(tmp_path / "anon"))
    (tmp_path / "none").mkdir()
    with pytest.raises(BackendError, match="neither a checkpoint nor checkpoint directories"):
        create_backend("diffusion", checkpoint=str(tmp_path / "none"))


def test_an_episodes_actions_are_bit_identical_alone_and_in_any_batch(trained):
    """One denoising loop over a batch; each episode's own noise stream and the batch-invariant
    network make its actions independent of who shares the batch."""
    _, cfg = trained

    def observation(episode: int, step: int):
        obs = scene_observation(step, 0.1 + episode / 40 + step / 100)
        obs.episode_id, obs.task_id = f"e{episode}", "libero_spatial/0"
        return obs

    def run(calls: list[list[int]] | None) -> dict:
        """Actions by (episode, step): `calls` groups the episodes of each step into infer_batch
        calls; None: each episode alone through infer."""
        backend = create_backend("diffusion", checkpoint=str(cfg.out), batch_invariant=True)
        for e in range(5):
            backend.reset(f"e{e}", "libero_spatial/0", seed=100 + e)
        out = {}
        for step in (0, 8, 16):
            if calls is None:
                out.update({(e, step): backend.infer(observation(e, step)) for e in range(5)})
                continue
            for group in calls:
                for e, actions in zip(group, backend.infer_batch([observation(e, step) for e in group]), strict=True):
                    out[e, step] = actions
        return out

    alone = run(None)
    for calls in ([[0, 1, 2, 3, 4]], [[3, 1], [4, 0, 2]], [[4], [2, 3, 0, 1]]):
        batched = run(calls)
        assert all(np.array_equal(batched[key], alone[key]) for key in alone), calls
    assert not np.array_equal(alone[0, 0], alone[1, 0])  # the episodes' noise streams differ


def test_a_refused_observation_fails_alone_in_a_batch(trained):
    _, cfg = trained
    backend = create_backend("diffusion", checkpoint=str(cfg.out))
    assert backend.max_batch == 1  # batching is offered with batch_invariant only
    assert create_backend("diffusion", checkpoint=str(cfg.out), batch_invariant=True).max_batch == 8
    backend.reset("known", "libero_spatial/0", seed=1)
    known, unknown = scene_observation(0), scene_observation(0)
    known.episode_id, unknown.episode_id = "known", "never-reset"
    results = backend.infer_batch([unknown, known])
    assert isinstance(results[0], BackendError) and "unknown episode" in str(results[0])
    assert isinstance(results[1], np.ndarray) and results[1].shape == (8, 7)


def test_batch_invariant_layers_compute_what_the_library_layers_do():
    """The per-sample linear and (transposed) convolutions are the same maps as torch's."""
    net = ConditionalUnet1D(UNetConfig(action_dim=7, cond_dim=10, channels=(16, 32), step_embed_dim=16))
    x, cond = torch.randn(3, 16, 7), torch.randn(3, 10)
    with torch.no_grad():
        library = net(x, torch.tensor([3, 50, 90]), cond)
        invariant = net.set_batch_invariant(True)(x, torch.tensor([3, 50, 90]), cond)
    torch.testing.assert_close(invariant, library, rtol=1e-4, atol=1e-5)


def _with_cup(demo):
    """`demo` in a scene with a second object, cup_1 (the keys demo_observation writes for it)."""
    n = len(demo)
    demo.obs["cup_1_pos"] = np.tile(np.array([0.4, -0.1, 0.9], np.float32), (n, 1))
    demo.obs["cup_1_quat"] = np.tile(np.array([0, 0, 0, 1], np.float32), (n, 1))
    return demo


def test_one_task_conditioned_policy_for_the_demonstrations_of_two_tasks(tmp_path):
    """Files of two tasks (one of them in two files) train one policy: the union of the scenes'
    keys, zeros where a scene lacks an object, a task index per window; the backend serves both
    tasks from the one checkpoint, each episode conditioned on its task, in one batch as alone."""
    from services.backends.diffusion.train import task_sets

    def attrs(task: int) -> dict:
        return {
            "agentic_exec": {"task_id": f"libero_spatial/{task}"},
            "problem_info": {"language_instruction": f"task {task}"},
        }

    root = tmp_path / "suite"
    save_demos(root / "a_clean.hdf5", [scene_demo(20)], attrs(0))
    save_demos(root / "a_pushed.hdf5", [scene_demo(18, shift=0.1)], attrs(0))
    save_demos(root / "b.hdf5", [_with_cup(scene_demo(22, shift=0.3))], attrs(1))
    cfg = TrainPolicyConfig(demos=root, out=tmp_path / "policy", steps=20, warmup_steps=2, **TINY, threads=1)
    summary = train_policy(cfg, progress=False)
    assert summary["tasks"] == ["libero_spatial/0", "libero_spatial/1"] and summary["demonstrations"] == 3
    config = json.loads((cfg.out / "config.json").read_text())["policy"]
    assert config["obs_keys"][-4:] == ["bowl_1_pos", "bowl_1_quat", "cup_1_pos", "cup_1_quat"]
    assert "cup_1_pos" not in config["task_keys"]["libero_spatial/0"]
    assert "cup_1_pos" in config["task_keys"]["libero_spatial/1"]

    # The windows of task 0 hold zeros where its scene has no cup; task 1's hold the cup.
    tasks = task_sets([load_demos(p) for p in sorted(root.glob("*.hdf5"))])
    policy_config = DiffusionConfig(**config)
    sampler = WindowSampler([one for _, one in tasks], policy_config.obs_keys, policy_config)
    cup = slice(policy_config.obs_dim - 7, policy_config.obs_dim)
    rows = np.arange(len(sampler))
    obs, _ = sampler.gather(rows)
    task = sampler.tasks(rows).numpy()
    assert set(task.tolist()) == {0, 1}
    assert np.all(obs[task == 0][..., cup].numpy() == 0) and np.all(obs[task == 1][..., cup].numpy()[..., 0] == 0.4)

    backend = create_backend("diffusion", checkpoint=str(cfg.out), batch_invariant=True)
    assert backend.metadata().settings["tasks"] == "libero_spatial/0,libero_spatial/1"
    with pytest.raises(BackendError, match="no policy for 'libero_object/0'"):
        backend.reset("x", "libero_object/0")

    def observation(episode: str, task: int, step: int):
        obs = scene_observation(step, 0.1 + step / 100)
        obs.privileged.update(
            {
                "cup_1/pos": np.array([0.4, -0.1, 0.9], np.float32),
                "cup_1/quat": np.array([0, 0, 0, 1], np.float32),
                "cup_1/bbox": np.array([-0.03, -0.03, 0, 0.03, 0.03, 0.1], np.float32),
            }
        )
        obs.episode_id, obs.task_id = episode, f"libero_spatial/{task}"
        return obs

    def run(batched: bool) -> list[np.ndarray]:
        for e, t in (("e0", 0), ("e1", 1)):
            backend.reset(e, f"libero_spatial/{t}", seed=7)  # the same noise: only the task differs
        out = []
        for step in (0, 8):
            pair = [observation("e0", 0, step), observation("e1", 1, step)]
            out += backend.infer_batch(pair) if batched else [backend.infer(o) for o in pair]
        return out

    alone = run(batched=False)
    assert all(np.array_equal(a, b) for a, b in zip(alone, run(batched=True), strict=True))
    assert not np.array_equal(alone[0], alone[1])  # the same observation and noise, another task


def test_a_policy_of_positions_seen_from_the_gripper_trains_and_serves_them(tmp_path):
    """--relative-objects: every body's position minus the gripper's, in training windows and in
    the backend's observation vectors alike; a task whose scene lacks the cup sees zeros there."""
    from agentic_exec.demos import observation_vector

    def attrs(task: int) -> dict:
        return {"agentic_exec": {"task_id": f"libero_spatial/{task}"}, "problem_info": {"n": task}}

    root = tmp_path / "suite"
    save_demos(root / "a.hdf5", [scene_demo(20)], attrs(0))
    save_demos(root / "b.hdf5", [_with_cup(scene_demo(22, shift=0.3))], attrs(1))
    cfg = TrainPolicyConfig(
        demos=root, out=tmp_path / "policy", steps=10, warmup_steps=2, **TINY, threads=1, relative_objects=True
    )
    train_policy(cfg, progress=False)
    config = json.loads((cfg.out / "config.json").read_text())["policy"]
    assert config["obs_keys"][-4:] == ["bowl_1_pos_rel", "bowl_1_quat", "cup_1_pos_rel", "cup_1_quat"]
    assert "cup_1_pos_rel" not in config["task_keys"]["libero_spatial/0"]

    backend = create_backend("diffusion", checkpoint=str(cfg.out))
    obs = scene_observation()
    obs.privileged.update(
        {
            "cup_1/pos": np.array([0.4, -0.1, 0.9], np.float32),
            "cup_1/quat": np.array([0, 0, 0, 1], np.float32),
            "cup_1/bbox": np.zeros(6, np.float32),
        }
    )
    obs.episode_id, obs.task_id = "e", "libero_spatial/1"
    backend.reset("e", "libero_spatial/1", seed=3)
    actions = backend.infer(obs)
    features = demo_observation(obs)
    vector = observation_vector(features, config["obs_keys"])
    cup = config["obs_keys"].index("cup_1_pos_rel")
    at = sum(config["obs_sizes"][:cup])
    np.testing.assert_array_equal(vector[at : at + 3], features["cup_1_pos"] - features["ee_pos"])
    policy, _ = load_policy(cfg.out)
    history = np.stack([vector, vector])[None]  # the first step's history: the observation twice
    expected = policy.sample(history, generator=torch.Generator().manual_seed(3), task=[1])[0]
    np.testing.assert_allclose(actions, np.clip(expected[:8], -1, 1), atol=1e-5)


def test_object_noise_shifts_each_object_position_of_a_window_by_one_offset_and_nothing_else(tmp_path):
    """--object-noise: one N(0, std) offset per object position and window, at every step of its
    history, none on the robot's state, quaternions or an object the window's task lacks; the
    training run with it draws the same batches otherwise."""
    from services.backends.diffusion.train import task_sets, union_keys

    def attrs(task: int) -> dict:
        return {"agentic_exec": {"task_id": f"libero_spatial/{task}"}, "problem_info": {"n": task}}

    root = tmp_path / "suite"
    save_demos(root / "a.hdf5", [scene_demo(20)], attrs(0))
    save_demos(root / "b.hdf5", [_with_cup(scene_demo(22, shift=0.3))], attrs(1))
    sets = [one for _, one in task_sets([load_demos(f) for f in sorted(root.glob("*.hdf5"))])]
    for relative in (False, True):
        keys, sizes = union_keys(sets, relative)
        config = DiffusionConfig(
            obs_keys=keys, obs_dim=sum(sizes), obs_sizes=sizes, tasks=["libero_spatial/0", "libero_spatial/1"],
            task_keys={"libero_spatial/0": [k for k in keys if not k.startswith("cup")], "libero_spatial/1": keys},
        )  # fmt: skip
        sampler = WindowSampler(sets, keys, config)
        rows = np.array([3, 10, 15, 25])  # two windows of each task (13 and 15 windows)
        assert sampler.index[rows, 3].tolist() == [0, 0, 1, 1]
        offsets = sampler.position_noise(rows, 0.05, np.random.default_rng(0))
        clean, _ = sampler.gather(rows)
        noisy, _ = sampler.gather(rows, offsets=offsets)
        diff = (noisy - clean).numpy()
        np.testing.assert_allclose(diff[:, 0], diff[:, 1], atol=1e-6)  # one offset per window
        ends = np.cumsum(sizes)
        for key, n, end in zip(keys, sizes, ends, strict=True):
            moved = np.abs(diff[:, :, end - n : end]).max(axis=(1, 2)) > 0
            position = key.endswith("_pos_rel" if relative else "_pos") and key != "ee_pos"
            expected = [position and not key.startswith("cup")] * 2 + [position] * 2
            assert moved.tolist() == expected, key
        assert 0.02 < np.abs(offsets[offsets != 0]).mean() < 0.08  # N(0, 0.05): mean |x| = 0.04

    one = sets[1]  # a policy of one task: sizes from the demonstrations themselves
    keys = one.default_policy_keys()
    names = [k for k in keys for _ in range(one.demos[0].obs[k].reshape(len(one.demos[0]), -1).shape[1])]
    sampler = WindowSampler(one, keys, DiffusionConfig(obs_keys=keys, obs_dim=len(names)))
    assert sorted({names[c] for c in sampler.position_columns[0]}) == ["bowl_1_pos", "cup_1_pos"]

    common = {"demos": root, "steps": 6, "warmup_steps": 2, **TINY, "threads": 1}
    train_policy(TrainPolicyConfig(out=tmp_path / "noisy", object_noise=0.02, **common), progress=False)
    train_policy(TrainPolicyConfig(out=tmp_path / "clean", **common), progress=False)
    noisy_loss, clean_loss = (
        [json.loads(line)["loss"] for line in (tmp_path / name / "losses.jsonl").read_text().splitlines()]
        for name in ("noisy", "clean")
    )
    assert len(noisy_loss) == len(clean_loss) == 6 and noisy_loss != clean_loss
    header = json.loads((tmp_path / "noisy" / "config.json").read_text())
    assert header["notes"]["train"]["object_noise"] == 0.02


def test_a_file_without_a_task_id_cannot_join_other_tasks(tmp_path):
    save_demos(tmp_path / "a.hdf5", [scene_demo(12)], {"problem_info": {"language_instruction": "a"}})
    tagged = {"agentic_exec": {"task_id": "libero_spatial/1"}, "problem_info": {"language_instruction": "b"}}
    save_demos(tmp_path / "b.hdf5", [scene_demo(12)], tagged)
    cfg = TrainPolicyConfig(demos=tmp_path, out=tmp_path / "p", steps=2, **TINY, threads=1)
    with pytest.raises(DemoError, match="names no task id"):
        train_policy(cfg, progress=False)
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(DemoError, match="without demonstration files"):
        train_policy(cfg.replace(demos=[empty]), progress=False)

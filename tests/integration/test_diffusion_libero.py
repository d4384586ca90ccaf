"""The Diffusion Policy end to end on real LIBERO: record two demonstrations with the scripted
expert, train a tiny policy for a few steps, serve it through the real gRPC action server and
run one LIBERO episode with it (it need not succeed); two tasks behind one server, as a policy
library of two checkpoints or as one task-conditioned policy."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

from agentic_exec.demos import PROPRIO_KEYS, load_demos
from services.action_server.server import ServerConfig, start_server
from services.backends.diffusion.settings import TrainPolicyConfig
from services.backends.diffusion.train import train_policy
from sim_worker.disturbance import DisturbanceConfig
from sim_worker.record import RecordConfig, record_demos
from sim_worker.rollout import RolloutConfig, run_rollout

pytestmark = pytest.mark.slow


def test_record_train_serve_and_run_an_episode(tmp_path):
    rollout = RolloutConfig(
        tasks=[0], episodes=2, workers=0, backend_options={"noise": 0.0}, run_dir=tmp_path / "record"
    )
    (row,) = record_demos(RecordConfig(rollout=rollout, out_dir=tmp_path / "demos"), progress=False)
    assert row["demos"] == 2 and row["file"]
    demos = load_demos(row["file"])
    assert demos.attrs["total"] == sum(len(d) for d in demos.demos) == row["steps"]
    assert demos.attrs["problem_info"]["language_instruction"] and demos.attrs["env_args"]["type"] == 1
    assert demos.attrs["agentic_exec"]["task_id"] == "libero_spatial/0"
    keys = demos.default_policy_keys()
    assert keys[:4] == list(PROPRIO_KEYS) and "akita_black_bowl_1_pos" in keys
    first = demos.demos[0]
    assert first.states.shape[0] == len(first) and first.attrs["init_state"].shape == first.states[0].shape
    assert np.abs(first.actions).max() <= 1.0

    cfg = TrainPolicyConfig(
        demos=row["file"],
        out=tmp_path / "policy",
        steps=5,
        batch_size=16,
        channels=(16, 32),
        step_embed_dim=16,
        threads=1,
    )
    summary = train_policy(cfg, progress=False)
    assert summary["steps"] == 5

    server = start_server(ServerConfig(port=0, backend="diffusion", backend_options={"checkpoint": str(cfg.out)}))
    try:
        result = run_rollout(
            RolloutConfig(
                tasks=[0], episodes=1, workers=0, policy_server=f"127.0.0.1:{server.port}", run_dir=tmp_path / "run"
            ),
            progress=False,
        )
    finally:
        server.stop()
    assert result["episodes"] == 1 and result["policy"]["backend"] == "diffusion"
    # the name the supervisor picks reference libraries by, over gRPC: this checkpoint's own
    assert result["policy"]["name"].startswith("diffusion-") and len(result["policy"]["name"]) == len("diffusion-") + 8
    episode = np.load(next((tmp_path / "run" / "episodes").glob("*.npz")))
    assert len(episode["actions"]) > 0 and np.abs(episode["actions"]).max() <= 1.0


def test_one_server_serves_two_tasks_from_a_library_or_one_task_conditioned_policy(tmp_path):
    rollout = RolloutConfig(
        tasks=[0, 1], episodes=1, workers=0, backend_options={"noise": 0.0}, run_dir=tmp_path / "record"
    )
    rows = record_demos(RecordConfig(rollout=rollout, out_dir=tmp_path / "demos"), progress=False)
    tiny = {"batch_size": 8, "channels": (16, 32), "step_embed_dim": 16, "threads": 1}
    for row in rows:
        train_policy(TrainPolicyConfig(demos=row["file"], out=tmp_path / "lib" / f"task{row['task']}", steps=2, **tiny))
    # the suite's directory of demonstration files: one policy conditioned on the task
    suite = train_policy(TrainPolicyConfig(demos=tmp_path / "demos", out=tmp_path / "suite", steps=2, **tiny))
    assert suite["tasks"] == ["libero_spatial/0", "libero_spatial/1"]
    for checkpoint in ("lib", "suite"):
        options = {"checkpoint": str(tmp_path / checkpoint)}
        server = start_server(ServerConfig(port=0, backend="diffusion", backend_options=options))
        try:
            result = run_rollout(
                RolloutConfig(
                    tasks=[0, 1], episodes=1, workers=0, max_steps=24, policy_server=f"127.0.0.1:{server.port}",
                    run_dir=tmp_path / f"run-{checkpoint}",
                ),
                progress=False,
            )  # fmt: skip
        finally:
            server.stop()
        # One server, two tasks: each episode's Reset picked its own task's checkpoint, or its
        # task's index in the one policy (the unit tests check the actions are conditioned so).
        assert result["episodes"] == 2 and result["policy"]["backend"] == "diffusion"
        assert {t: r["episodes"] for t, r in result["per_task"].items()} == {"0": 1, "1": 1}, checkpoint


def test_record_demos_command_writes_the_file_with_jittered_execution_and_placements(tmp_path):
    command = [sys.executable, "-m", "agentic_exec.cli", "record-demos", "--suite", "libero_object", "--tasks", "0",
               "--episodes", "1", "--workers", "0", "--no-progress", "--run-dir", str(tmp_path / "run"),
               "--out", str(tmp_path / "demos"), "--jitter", "0.05", "--placement-jitter", "0.01"]  # fmt: skip
    result = subprocess.run(command, capture_output=True, text=True, timeout=300)
    assert result.returncode == 0, result.stderr
    demos = load_demos(tmp_path / "demos" / "libero_object_t00_demo.hdf5")
    assert len(demos.demos) == 1 and demos.attrs["agentic_exec"]["policy"]["backend"] == "scripted"
    (demo,) = demos.demos
    # Every executed arm command carries the jitter, the gripper's never; the labels are the commands.
    assert demo.executed_actions is not None
    assert np.all(np.any(demo.executed_actions[:, :6] != demo.actions[:, :6], axis=1))
    assert np.array_equal(demo.executed_actions[:, 6], demo.actions[:, 6])
    assert 0.02 < np.std(demo.executed_actions[:, :6] - demo.actions[:, :6]) < 0.08
    assert json.loads((tmp_path / "run" / "config.json").read_text())["disturbance"]["placement"] == 0.01
    # Another recording into the same --out is refused before it runs an episode (it used to
    # write over the file); the same --run-dir resumes this one and writes it again.
    again = [*command[:command.index("--run-dir")], "--run-dir", str(tmp_path / "other"),
             *command[command.index("--out"):]]  # fmt: skip
    refused = subprocess.run(again, capture_output=True, text=True, timeout=300)
    assert refused.returncode != 0 and "Traceback" not in refused.stderr
    assert f"written by the recording in {tmp_path / 'run'}: --run-dir {tmp_path / 'run'} resumes" in refused.stderr
    assert not (tmp_path / "other").exists() or not list((tmp_path / "other").glob("episodes*"))
    assert load_demos(tmp_path / "demos" / "libero_object_t00_demo.hdf5").demos[0].actions.tobytes() == (
        demo.actions.tobytes()
    )
    resumed = subprocess.run(command, capture_output=True, text=True, timeout=300)
    assert resumed.returncode == 0, resumed.stderr


def test_pushed_demonstrations_keep_the_experts_commands_as_labels(tmp_path):
    rollout = RolloutConfig(
        tasks=[0], episodes=1, workers=0, backend_options={"noise": 0.0}, run_dir=tmp_path / "record",
        disturbance=DisturbanceConfig(enabled=True, window=(0.05, 0.1)),
    )  # fmt: skip
    (row,) = record_demos(RecordConfig(rollout=rollout, out_dir=tmp_path / "demos"), progress=False)
    assert row["demos"] == 1, "the expert recovers from this push and succeeds"
    (demo,) = load_demos(row["file"]).demos
    start = demo.attrs["disturbed_at"]
    pushed = np.zeros(len(demo), dtype=bool)
    pushed[start : start + 5] = True
    # What the robot executed differs exactly on the pushed steps; the labels are the expert's
    # commands, inside [-1, 1], where the noise reaches +-3 (clipped by the env, not here).
    assert demo.executed_actions is not None
    differs = np.any(demo.executed_actions != demo.actions, axis=1)
    assert np.array_equal(differs, pushed)
    assert np.abs(demo.actions).max() <= 1.0 and np.abs(demo.executed_actions[pushed]).max() > 1.0

"""`agentic-exec rollout` end to end: real action server on 127.0.0.1:0, real LIBERO episodes."""

import json
import subprocess
import sys

import numpy as np
import pytest

from sim_worker.disturbance import DisturbanceConfig
from sim_worker.rollout import RolloutConfig, RolloutError, run_rollout

pytestmark = pytest.mark.slow


def _cli(*args, timeout=600):
    return subprocess.run(
        [sys.executable, "-m", "agentic_exec.cli", *args], capture_output=True, text=True, timeout=timeout
    )


def test_expert_episode_through_the_action_server_succeeds(tmp_path):
    """Noise-free expert on libero_spatial task 0: success is reported, and it ends the episode early."""
    cfg = RolloutConfig(
        suite="libero_spatial",
        tasks=[0],
        episodes=1,
        workers=0,
        backend="scripted",
        backend_options={"noise": 0.0},
        run_dir=tmp_path,
    )
    summary = run_rollout(cfg, progress=False)
    assert summary["episodes"] == 1 and summary["successes"] == 1
    (row,) = [json.loads(line) for line in (tmp_path / "episodes.jsonl").read_text().splitlines()]
    assert row["success"] and row["steps"] < summary["budget"]
    (npz,) = (tmp_path / "episodes").glob("*.npz")
    data = np.load(npz)
    assert bool(data["success"]) and data["actions"].shape == (row["steps"], 7)
    assert data["proprio"].shape == (row["steps"] + 1, 16)


def test_a_policy_that_does_nothing_fails_at_the_budget_with_the_disturbance_recorded(tmp_path):
    cfg = RolloutConfig(
        suite="libero_spatial",
        tasks=[1],
        episodes=1,
        workers=0,
        backend="constant",
        disturbance=DisturbanceConfig(enabled=True),
        run_dir=tmp_path,
    )
    summary = run_rollout(cfg, progress=False)
    assert summary["successes"] == 0
    (npz,) = (tmp_path / "episodes").glob("*.npz")
    data = np.load(npz)
    start = int(data["disturbed_at"])
    assert data["actions"].shape == (summary["budget"], 7) and 0 <= start <= summary["budget"] // 2
    executed, planned = data["actions"], data["policy_actions"]
    changed = np.flatnonzero(np.any(executed != planned, axis=1))
    assert list(changed) == list(range(start, start + 5))
    assert np.abs(executed[changed]).max() > 1.0  # U(-3, 3), not clipped before execution


def test_cli_runs_parallel_workers_and_writes_the_run_directory(tmp_path):
    out = tmp_path / "run"
    result = _cli(
        "rollout",
        "--backend",
        "constant",
        "--tasks",
        "0-1",
        "--episodes",
        "1",
        "--workers",
        "2",
        "--run-dir",
        str(out),
        "--no-progress",
    )
    assert result.returncode == 0, result.stderr
    assert "success per task" in result.stdout and "all" in result.stdout
    summary = json.loads((out / "summary.json").read_text())
    assert summary["episodes"] == 2 and set(summary["per_task"]) == {"0", "1"}
    assert len(summary["worker_startup"]) == 2
    assert (out / "success.png").stat().st_size > 0 and len(list((out / "episodes").glob("*.npz"))) == 2


@pytest.mark.parametrize(
    "args, message",
    [
        (["--tasks", "0-12"], "tasks are 0-9"),
        (["--episodes", "0"], "--episodes must be > 0"),
        (["--backend", "nope"], "known backends"),
    ],
)
def test_cli_refuses_bad_input_without_a_traceback(args, message, tmp_path):
    result = _cli("rollout", "--run-dir", str(tmp_path), *args, timeout=120)
    assert result.returncode != 0
    assert message in result.stderr and "Traceback" not in result.stderr


def test_an_unreachable_policy_server_is_a_clear_error(tmp_path):
    cfg = RolloutConfig(
        tasks=[0],
        episodes=1,
        workers=0,
        policy_server="127.0.0.1:9",
        call_timeout_s=0.5,
        reconnect_s=1.0,
        run_dir=tmp_path,
    )
    with pytest.raises(RolloutError, match="127.0.0.1:9"):
        run_rollout(cfg, progress=False)


def test_cameras_are_rendered_and_sent_only_when_the_policy_asks(tmp_path):
    """A policy whose metadata asks for cameras gets both 128x128 views over gRPC at every step."""
    from services.action_server.server import ServerConfig, start_server

    seen = []

    class Recording:
        def __init__(self):
            from services.backends.constant import ConstantBackend

            self.inner = ConstantBackend(cameras="agentview:128x128,wrist:128x128")

        def metadata(self):
            return self.inner.metadata()

        def reset(self, *args):
            self.inner.reset(*args)

        def infer(self, obs):
            seen.append({k: v.shape for k, v in obs.images.items()})
            return self.inner.infer(obs)

        def close(self):
            pass

    server = start_server(ServerConfig(port=0, backend="constant"), backend=Recording())
    try:
        cfg = RolloutConfig(
            tasks=[0], episodes=1, workers=0, max_steps=3, policy_server=f"127.0.0.1:{server.port}", run_dir=tmp_path
        )
        summary = run_rollout(cfg, progress=False)
    finally:
        server.stop()
    assert summary["episodes"] == 1 and summary["budget"] == 3
    assert seen == [{"agentview": (128, 128, 3), "wrist": (128, 128, 3)}] * 3

"""Runs that survive killed processes: real `agentic-exec` processes, real LIBERO episodes.

A rollout worker killed mid-episode is replaced and its episode run again; an action server or
supervisor killed and restarted on the same port is waited for and the interrupted episode run
again; a stopped rollout rerun on its run directory runs only the missing episodes.
"""

from __future__ import annotations

import contextlib
import json
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

from agentic_exec.processes import ROOT, started_process
from sim_worker.episode import episode_seed

pytestmark = [pytest.mark.slow, pytest.mark.timeout(400)]

SHORT = ["--backend", "constant", "--max-steps", "60", "--no-progress", "--no-save-episodes"]


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _start(*args: str, log: Path) -> subprocess.Popen:
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    return subprocess.Popen(
        [sys.executable, "-m", "agentic_exec.cli", *args],
        cwd=ROOT,
        env=env,
        stdout=subprocess.DEVNULL,
        stderr=log.open("w"),
        start_new_session=True,
    )


def _rows(run_dir: Path) -> list[dict]:
    path = run_dir / "episodes.jsonl"
    if not path.exists():
        return []
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]


def _wait_rows(run_dir: Path, n: int, proc: subprocess.Popen, timeout_s: float = 180) -> None:
    deadline = time.monotonic() + timeout_s
    while len(_rows(run_dir)) < n:
        assert proc.poll() is None, f"exited early with {proc.returncode}"
        assert time.monotonic() < deadline, f"fewer than {n} episodes within {timeout_s} s"
        time.sleep(0.2)


def _children(pid: int) -> list[int]:
    """Worker processes (spawned) of `pid`."""
    found = []
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            ppid = int((entry / "stat").read_text().rsplit(")", 1)[1].split()[1])
            cmdline = (entry / "cmdline").read_bytes()
        except (OSError, IndexError, ValueError):
            continue
        if ppid == pid and b"spawn_main" in cmdline:
            found.append(int(entry.name))
    return found


def _finish(proc: subprocess.Popen, timeout_s: float = 240) -> int:
    try:
        return proc.wait(timeout=timeout_s)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)
        raise


def _check_complete(run_dir: Path, tasks: list[int], episodes: int) -> None:
    rows = _rows(run_dir)
    ids = [r["episode_id"] for r in rows]
    assert len(ids) == len(set(ids)) == len(tasks) * episodes, ids
    expected = {episode_seed(0, "libero_spatial", t, e) for t in tasks for e in range(episodes)}
    assert {r["seed"] for r in rows} == expected  # seeds as planned, whoever ran them
    summary = json.loads((run_dir / "summary.json").read_text())
    assert summary["episodes"] == len(tasks) * episodes


def test_a_worker_killed_mid_episode_is_replaced_and_every_episode_counted_once(tmp_path):
    run_dir = tmp_path / "run"
    log = tmp_path / "rollout.log"
    proc = _start(
        "rollout", *SHORT, "--tasks", "0-1", "--episodes", "2", "--workers", "2", "--run-dir", str(run_dir), log=log
    )
    try:
        _wait_rows(run_dir, 1, proc)
        workers = _children(proc.pid)
        assert len(workers) == 2, workers
        os.kill(workers[0], signal.SIGKILL)
        assert _finish(proc) == 0, log.read_text()[-3000:]
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
    _check_complete(run_dir, [0, 1], 2)
    assert "exited with code -9" in log.read_text()


@pytest.mark.parametrize("service", ["action-server", "supervisor"])
def test_a_service_killed_and_restarted_is_waited_for_and_the_episode_run_again(tmp_path, service):
    port = _free_port()
    if service == "action-server":
        command = ("serve", "--backend", "constant", "--port", str(port))
        connect = ["--policy-server", f"127.0.0.1:{port}"]
    else:
        command = ("supervise", "--policy", "always-execute", "--port", str(port), "--no-rest")
        connect = ["--supervisor-server", f"127.0.0.1:{port}"]
    run_dir = tmp_path / "run"
    log = tmp_path / "rollout.log"
    rollout = None
    with contextlib.ExitStack() as stack:
        server, _ = stack.enter_context(started_process(*command, log_file=tmp_path / "server.log"))
        try:
            rollout = _start(
                "rollout", *SHORT, *connect, "--tasks", "0", "--episodes", "3", "--workers", "1",
                "--run-dir", str(run_dir), log=log,
            )  # fmt: skip
            _wait_rows(run_dir, 1, rollout)
            time.sleep(0.5)  # into the next episode
            server.kill()
            server.wait()
            time.sleep(3.0)
            with started_process(*command, log_file=tmp_path / "server2.log"):
                assert _finish(rollout) == 0, log.read_text()[-3000:]
        finally:
            if rollout is not None and rollout.poll() is None:
                os.killpg(rollout.pid, signal.SIGKILL)
    _check_complete(run_dir, [0], 3)
    assert "running it again" in log.read_text()


def test_a_stopped_rollout_rerun_on_its_run_directory_runs_only_the_missing_episodes(tmp_path):
    run_dir = tmp_path / "run"
    args = ("rollout", *SHORT, "--tasks", "0", "--episodes", "3", "--workers", "1", "--run-dir", str(run_dir))
    first = _start(*args, log=tmp_path / "first.log")
    try:
        _wait_rows(run_dir, 1, first)
        os.killpg(first.pid, signal.SIGKILL)  # the whole run, workers included: nothing is cleaned up
        first.wait()
    finally:
        if first.poll() is None:
            os.killpg(first.pid, signal.SIGKILL)
    done_before = [r["episode_id"] for r in _rows(run_dir)]
    assert 1 <= len(done_before) < 3
    second = _start(*args, log=tmp_path / "second.log")
    assert _finish(second) == 0, (tmp_path / "second.log").read_text()[-3000:]
    _check_complete(run_dir, [0], 3)
    assert f"{len(done_before)} of 3 episodes already finished" in (tmp_path / "second.log").read_text()
    assert [r["episode_id"] for r in _rows(run_dir)][: len(done_before)] == done_before


def test_a_rerun_with_other_settings_on_the_same_run_directory_is_refused(tmp_path):
    run_dir = tmp_path / "run"
    run_dir.mkdir()
    (run_dir / "config.json").write_text(json.dumps({"suite": "libero_spatial", "seed": 7}))
    (run_dir / "episodes.jsonl").write_text("")
    result = subprocess.run(
        [sys.executable, "-m", "agentic_exec.cli", "rollout", *SHORT, "--tasks", "0", "--episodes", "1"]
        + ["--workers", "0", "--run-dir", str(run_dir)],
        capture_output=True,
        text=True,
        timeout=120,
        cwd=ROOT,
        env={**os.environ, "PYTHONPATH": str(ROOT)},
    )
    assert result.returncode == 1 and "other settings (seed)" in result.stderr and "Traceback" not in result.stderr


def test_collect_references_survives_a_killed_worker(tmp_path):
    run_dir = tmp_path / "run"
    out = tmp_path / "refs"
    log = tmp_path / "collect.log"
    proc = _start(
        "collect-references", "--tasks", "0", "--successes", "2", "--max-episodes", "4", "--workers", "2",
        "--option", "noise=0", "--no-progress", "--run-dir", str(run_dir), "--out", str(out), log=log,
    )  # fmt: skip
    try:
        deadline = time.monotonic() + 120
        while len(_children(proc.pid)) < 2:
            assert proc.poll() is None and time.monotonic() < deadline, log.read_text()[-3000:]
            time.sleep(0.2)
        # Right away: a round of two noise-free episodes can end within seconds on a fast machine,
        # and its workers with it; a worker killed while it builds its env is as much a dead worker.
        time.sleep(0.5)
        workers = _children(proc.pid)
        assert workers and not _rows(run_dir / "round00"), "the first round ended before a worker could be killed"
        os.kill(workers[0], signal.SIGKILL)
        assert _finish(proc) == 0, log.read_text()[-3000:]
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
    assert "exited with code -9" in log.read_text()
    assert len(list(out.glob("*"))) == 1
    rows = [r for sub in run_dir.glob("round*") for r in _rows(sub)]
    assert len({r["episode_id"] for r in rows}) == len(rows)

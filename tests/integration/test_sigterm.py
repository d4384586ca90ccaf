"""SIGTERM (kill, docker stop, a batch scheduler's time limit) stops a long command as Ctrl-C
does: the simulation workers it started are stopped with it, not left running, and `eval`
records the wall time it spent. Real `agentic-exec eval`, real LIBERO worker."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

pytestmark = pytest.mark.slow


def _children(pid: int) -> set[int]:
    found = set()
    for task in Path(f"/proc/{pid}/task").glob("*"):
        text = (task / "children").read_text() if (task / "children").exists() else ""
        found |= {int(c) for c in text.split()}
    return found


def _alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        return False
    return state != "Z"


@pytest.mark.skipif(not Path("/proc/self/task").exists(), reason="reads child processes from /proc")
def test_a_terminated_eval_stops_its_workers_and_records_its_wall_time(tmp_path):
    run = tmp_path / "run"
    proc = subprocess.Popen(
        [sys.executable, "-m", "agentic_exec.cli", "eval", "--suites", "libero_spatial", "--tasks", "0",
         "--episodes", "3", "--supervisors", "always-execute", "--frozen", "nr=scripted,recover=false",
         "--max-steps", "300", "--workers", "1", "--no-progress", "--run-dir", str(run)],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    deadline = time.monotonic() + 120
    workers: set[int] = set()
    try:
        while time.monotonic() < deadline and not workers:  # the simulation worker, started by the rollout
            time.sleep(0.5)
            workers = {c for c in _children(proc.pid) if "spawn_main" in Path(f"/proc/{c}/cmdline").read_text()}
        assert workers, "no worker process started"
        time.sleep(3)
        proc.send_signal(signal.SIGTERM)
        _, err = proc.communicate(timeout=60)
        assert proc.returncode == 128 + signal.SIGTERM
        assert "Traceback" not in err
        time.sleep(2)
        assert not [w for w in workers if _alive(w)], "a worker outlived the command"
        assert float((run / "wall_s.txt").read_text()) > 0
    finally:  # never leave a process behind, whatever the asserts said
        for pid in {proc.pid, *workers}:
            if _alive(pid):
                os.kill(pid, signal.SIGKILL)
        proc.wait(timeout=60)

"""`agentic-exec up`: the whole topology (action server, trainer, supervisor, a worker) as local
processes; a killed service is restarted and the worker carries on; Ctrl-C stops all, exit 0."""

from __future__ import annotations

import os
import re
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from agentic_exec.processes import ROOT

pytestmark = [pytest.mark.slow, pytest.mark.timeout(400)]


def _episodes(cwd: Path) -> int:
    return sum(len(p.read_text().splitlines()) for p in cwd.glob("runs/workers/*/episodes.jsonl"))


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    return Path(f"/proc/{pid}").exists() and "zombie" not in Path(f"/proc/{pid}/status").read_text()


def test_up_runs_the_topology_survives_a_killed_service_and_stops_cleanly(tmp_path):
    proc = subprocess.Popen(
        [sys.executable, "-m", "agentic_exec.cli", "up", "--free-ports", "--workers", "1", "--max-steps", "30"]
        + ["--logs", "logs"],
        cwd=tmp_path,
        env={**os.environ, "PYTHONPATH": str(ROOT)},
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    lines: list[str] = []
    reader = threading.Thread(target=lambda: lines.extend(proc.stdout), daemon=True)
    reader.start()

    def wait_for(predicate, what: str, timeout_s: float = 180) -> None:
        deadline = time.monotonic() + timeout_s
        while not predicate():
            assert proc.poll() is None, f"up exited with {proc.returncode}:\n" + "".join(lines)
            assert time.monotonic() < deadline, f"no {what} within {timeout_s} s:\n" + "".join(lines)
            time.sleep(0.3)

    try:
        wait_for(lambda: any("all services up" in line for line in lines), "start")
        text = "".join(lines)
        for name in ("action-server", "trainer", "supervisor"):
            assert re.search(rf"^{name}\s+healthy", text, re.M), text
        pids = {m.group(1): int(m.group(2)) for m in re.finditer(r"^(\S+)\s+starting\s+pid (\d+)", text, re.M)}
        assert set(pids) == {"action-server", "trainer", "supervisor", "sim-worker-1"}
        wait_for(lambda: _episodes(tmp_path) >= 1, "episode")

        os.kill(pids["action-server"], signal.SIGKILL)
        wait_for(lambda: any(re.match(r"action-server\s+restarted", line) for line in lines), "restart")
        before = _episodes(tmp_path)
        wait_for(lambda: _episodes(tmp_path) >= before + 2, "episodes after the restart")

        proc.send_signal(signal.SIGINT)
        assert proc.wait(timeout=90) == 0, "".join(lines)
    finally:
        if proc.poll() is None:
            proc.kill()
    reader.join(timeout=5)
    text = "".join(lines)
    for name in ("sim-worker-1", "supervisor", "trainer", "action-server"):
        assert re.search(rf"^{name}\s+stopped", text, re.M), text
    restarted = [int(m.group(1)) for m in re.finditer(r"^action-server\s+restarted\s+pid (\d+)", text, re.M)]
    assert not any(_alive(pid) for pid in [*pids.values(), *restarted])

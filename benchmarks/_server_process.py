"""Start `agentic-exec serve` in a child process and learn its port from its log line."""

from __future__ import annotations

import re
import subprocess
import sys
import time

_LISTENING = re.compile(r"listening on (\S+):(\d+)")


def launch(backend: str, options: dict[str, object] | None = None, timeout_s: float = 60.0):
    """Returns (process, "127.0.0.1:PORT"); the caller terminates the process."""
    cmd = [sys.executable, "-m", "agentic_exec.cli", "serve", "--backend", backend, "--port", "0"]
    for key, value in (options or {}).items():
        cmd += ["--option", f"{key}={value}"]
    proc = subprocess.Popen(cmd, stderr=subprocess.PIPE, stdout=subprocess.DEVNULL, text=True)
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        line = proc.stderr.readline()
        if not line and proc.poll() is not None:
            raise RuntimeError(f"action server exited with code {proc.returncode}")
        match = _LISTENING.search(line)
        if match:
            return proc, f"127.0.0.1:{match.group(2)}"
    proc.kill()
    raise RuntimeError("action server did not report its port in time")

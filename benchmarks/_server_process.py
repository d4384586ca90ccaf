"""Start an `agentic-exec` server subcommand in a child process, as deployed, and learn its
address from its "listening on HOST:PORT" log line."""

from __future__ import annotations

import contextlib
import os
import re
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
_LISTENING = re.compile(r"listening on (\S+):(\d+)")


@contextlib.contextmanager
def server_process(*args: str, env: dict[str, str] | None = None, timeout_s: float = 60.0) -> Iterator[str]:
    """`agentic-exec <args>` (e.g. "serve", "--backend", "scripted", "--port", "0") in a child
    process with extra environment `env`; yields "127.0.0.1:PORT" and terminates it on exit."""
    cmd = [sys.executable, "-m", "agentic_exec.cli", *args]
    environ = {**os.environ, **(env or {})}
    proc = subprocess.Popen(cmd, cwd=ROOT, env=environ, stderr=subprocess.PIPE, stdout=subprocess.DEVNULL, text=True)
    try:
        deadline = time.monotonic() + timeout_s
        while True:
            line = proc.stderr.readline()
            if not line and proc.poll() is not None:
                raise RuntimeError(f"{' '.join(args[:1])} exited with code {proc.returncode} before listening")
            if match := _LISTENING.search(line):
                break
            if time.monotonic() > deadline:
                raise RuntimeError(f"{' '.join(args[:1])} did not report its port within {timeout_s} s")
        # Keep draining its log so a full pipe never blocks the server.
        threading.Thread(target=lambda: [None for _ in proc.stderr], daemon=True).start()
        yield f"127.0.0.1:{match.group(2)}"
    finally:
        proc.terminate()
        proc.wait(timeout=20)

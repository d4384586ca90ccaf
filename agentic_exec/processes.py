"""Start an `agentic-exec` server subcommand in a child process, as deployed, and learn its
address from its "listening on HOST:PORT" log line (benchmarks, `agentic-exec train`, tests)."""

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
def server_process(
    *args: str, env: dict[str, str] | None = None, timeout_s: float = 60.0, log_file: Path | None = None
) -> Iterator[str]:
    """`agentic-exec <args>` (e.g. "serve", "--backend", "scripted", "--port", "0") in a child
    process with extra environment `env`; yields "127.0.0.1:PORT" and terminates it on exit.
    Its log goes on into `log_file` when given (else it is drained and dropped)."""
    with started_process(*args, env=env, timeout_s=timeout_s, log_file=log_file) as (_, address):
        yield address


@contextlib.contextmanager
def started_process(
    *args: str, env: dict[str, str] | None = None, timeout_s: float = 60.0, log_file: Path | None = None
) -> Iterator[tuple[subprocess.Popen, str]]:
    """As `server_process`, yielding (the process, "127.0.0.1:PORT") so a caller can kill it."""
    cmd = [sys.executable, "-m", "agentic_exec.cli", *args]
    environ = {
        **os.environ,
        "PYTHONPATH": os.pathsep.join(filter(None, [str(ROOT), os.environ.get("PYTHONPATH")])),
        **(env or {}),
    }
    # The caller's working directory, so relative paths among `args` name what the caller meant (a
    # run directory's checkpoints); PYTHONPATH above makes it import this checkout whatever the cwd.
    proc = subprocess.Popen(cmd, env=environ, stderr=subprocess.PIPE, stdout=subprocess.DEVNULL, text=True)
    log = log_file.open("a") if log_file is not None else None
    try:
        deadline = time.monotonic() + timeout_s
        while True:
            line = proc.stderr.readline()
            if log is not None:
                log.write(line)
            if not line and proc.poll() is not None:
                raise RuntimeError(f"{' '.join(args[:1])} exited with code {proc.returncode} before listening")
            if match := _LISTENING.search(line):
                break
            if time.monotonic() > deadline:
                raise RuntimeError(f"{' '.join(args[:1])} did not report its port within {timeout_s} s")
        # Keep draining its log so a full pipe never blocks the server.
        threading.Thread(target=_drain, args=(proc.stderr, log), daemon=True).start()
        yield proc, f"127.0.0.1:{match.group(2)}"
    finally:
        if proc.poll() is None:
            proc.terminate()
            try:
                proc.wait(timeout=20)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()


def _drain(stream, log) -> None:
    for line in stream:
        if log is not None:
            log.write(line)
            log.flush()

"""The job commands' logging: warnings, errors and notices reach the console, other INFO lines
do not; the live page's URL is a notice (information the user needs, not a warning)."""

from __future__ import annotations

import logging
import subprocess
import sys
from pathlib import Path

from agentic_exec.logs import NOTICE, shown_on_console


def _record(level: int, **extra) -> logging.LogRecord:
    record = logging.LogRecord("x", level, __file__, 1, "message", None, None)
    record.__dict__.update(extra)
    return record


def test_the_console_shows_warnings_errors_and_notices_only():
    assert shown_on_console(_record(logging.WARNING)) and shown_on_console(_record(logging.ERROR))
    assert shown_on_console(_record(logging.INFO, **NOTICE))
    assert not shown_on_console(_record(logging.INFO)) and not shown_on_console(_record(logging.DEBUG))


def test_configure_job_logging_prints_notices_at_info():
    code = (
        "import logging; from agentic_exec.logs import NOTICE, configure_job_logging; configure_job_logging(); "
        "log = logging.getLogger('job'); log.info('chatter'); log.info('the notice', extra=NOTICE); "
        "log.warning('the warning')"
    )
    root = Path(__file__).resolve().parents[2]
    done = subprocess.run([sys.executable, "-c", code], cwd=root, capture_output=True, text=True, timeout=60)
    assert done.returncode == 0, done.stderr
    assert done.stderr.splitlines() == ["INFO job: the notice", "WARNING job: the warning"]


def test_the_live_page_url_is_a_notice(caplog):
    from services.local import local_services

    services = local_services(policy_server="127.0.0.1:1", supervisor="always-execute")
    with caplog.at_level(logging.INFO, logger="services.local"), services as endpoints:
        url = endpoints.supervisor_rest
    (record,) = [r for r in caplog.records if "live page" in r.getMessage()]
    assert record.levelno == logging.INFO and shown_on_console(record)
    assert url and f"{url}/" in record.getMessage()

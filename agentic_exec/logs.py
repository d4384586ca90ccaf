"""Logging of the job commands (rollout, collect-references, record-demos, train, headroom,
train-policy): warnings and errors, plus the INFO lines marked as notices, which the person at
the console needs (where a supervisor's live page is, that a run resumes, that a reference
library is collected first). Other INFO lines stay out of the progress bars. The services' own
commands (serve, supervise, trainer) log at their --log-level, where a notice is the INFO line
it is.

    log.info("supervisor (%s) live page: %s/", policy, url, extra=NOTICE)
"""

from __future__ import annotations

import logging

#: `extra=` of an INFO line meant for the person running a command.
NOTICE = {"notice": True}

FORMAT = "%(levelname)s %(name)s: %(message)s"


def shown_on_console(record: logging.LogRecord) -> bool:
    """What a job command prints: warnings, errors and notices."""
    return record.levelno >= logging.WARNING or getattr(record, "notice", False)


def configure_job_logging(fmt: str = FORMAT) -> None:
    """One stderr handler on the root logger that prints what `shown_on_console` passes. Like
    `logging.basicConfig`, it leaves logging that is configured already (an embedding program,
    pytest) alone."""
    root = logging.getLogger()
    if root.handlers:
        return
    handler = logging.StreamHandler()
    handler.setFormatter(logging.Formatter(fmt))
    handler.addFilter(shown_on_console)
    root.addHandler(handler)
    root.setLevel(logging.INFO)

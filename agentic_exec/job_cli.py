"""How a job command runs: `rollout`, `collect-references`, `record-demos`, `train-policy`,
`train` and `headroom` all go through `run_job`, so they answer alike:

    exit 2    the options make no valid config (one line naming the flags), or the job refused them
    exit 130  Ctrl-C, with where the partial results are
    exit 1    the job failed (one line), or its report says it did not get what was asked
    exit 0    otherwise

Logging is the job commands' one format (`agentic_exec.logs`): warnings, errors and notices on
stderr; the report goes to stdout. The services' commands (serve, supervise, trainer) keep their
own loop: they run until stopped and log at their --log-level.
"""

from __future__ import annotations

import re
import sys
from collections.abc import Callable, Sequence
from typing import TypeVar

from pydantic import BaseModel

C = TypeVar("C")
R = TypeVar("R")


def config_message(exc: Exception, models: Sequence[type[BaseModel]] = (), flags: dict[str, str] | None = None) -> str:
    """A config error as one line, the field names of `models` replaced by the flags that set them."""
    from pydantic import ValidationError

    from agentic_exec.settings_cli import describe_validation_error, name_flags

    text = describe_validation_error(exc) if isinstance(exc, ValidationError) else str(exc)
    text = re.sub(r"^invalid \w+Config: ", "", text)
    for model in models:
        text = name_flags(text, model, flags)
    return text


def report_console(width: int = 160):
    """The console a report is printed on: off a terminal rich assumes 80 columns, and the
    tables and instructions read better on one line of `width`."""
    from rich.console import Console

    return Console() if sys.stdout.isatty() else Console(width=width)


def run_job(
    name: str,
    make_config: Callable[[], C],
    work: Callable[[C], R],
    report: Callable[[C, R], int | None],
    *,
    models: Sequence[type[BaseModel]] = (),
    flags: dict[str, str] | None = None,
    refused: tuple[type[BaseException], ...] = (),
    failures: tuple[type[BaseException], ...] = (RuntimeError, ValueError),
    interrupted: Callable[[C], str] = lambda cfg: "",
    failed: Callable[[C], str] = lambda cfg: "",
) -> int:
    """Run job `name`: `make_config()` builds its config from the parsed options (a pydantic
    ValidationError or a ValueError there is a usage error), `work(cfg)` does the job and
    `report(cfg, result)` prints what it did and returns the exit status (None: 0).

    `models` (and `flags`, field -> flag where a flag is not `--field-name`) name the flags in
    config errors; exceptions of `refused` raised by the work are usage errors too (a backend
    that refuses its options), those of `failures` a failed job. `interrupted(cfg)` and
    `failed(cfg)` add where the partial results are (or how to resume) to those lines."""
    from rich.console import Console

    from agentic_exec.logs import configure_job_logging

    configure_job_logging()
    # soft_wrap: an error stays one line off a terminal too (rich would break it at 80 columns)
    console = Console(stderr=True, soft_wrap=True)
    try:
        cfg = make_config()
    except ValueError as exc:  # pydantic's ValidationError is a ValueError too
        console.print(f"[red]error:[/red] {config_message(exc, models, flags)}")
        return 2
    try:
        result = work(cfg)
    except KeyboardInterrupt:
        console.print(f"[yellow]interrupted[/yellow]{_then(interrupted(cfg))}")
        return 130
    except refused as exc:
        console.print(f"[red]error:[/red] {exc}")
        return 2
    except failures as exc:
        console.print(f"[red]{name} failed:[/red] {exc}{_then(failed(cfg), ' ')}")
        return 1
    status = report(cfg, result)
    return 0 if status is None else status


def _then(hint: str, sep: str = "; ") -> str:
    return f"{sep}{hint}" if hint else ""

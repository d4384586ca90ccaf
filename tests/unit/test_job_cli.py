"""The job commands' one runner (agentic_exec/job_cli.py): a bad config is exit 2 with one line
naming the flags, Ctrl-C 130, a failure 1, the report's status otherwise; and `headroom`'s options
come from HeadroomConfig, in the text forms its report's command line writes."""

from __future__ import annotations

import shlex

import pytest
from pydantic import Field

from agentic_exec.config import Config
from agentic_exec.job_cli import run_job


class JobConfig(Config):
    call_timeout_s: float = Field(default=1.0, gt=0)
    episodes: int = 1

    def check(self) -> list[str]:
        return [] if self.episodes > 0 else [f"episodes must be > 0, got {self.episodes}"]


def _run(work, config=lambda: JobConfig(), report=lambda cfg, result: None, **kw) -> int:
    return run_job("job", config, work, report, models=(JobConfig,), flags={"call_timeout_s": "--call-timeout"}, **kw)


def test_a_bad_config_is_exit_2_with_one_line_naming_the_flags(capsys):
    assert _run(lambda cfg: None, lambda: JobConfig(episodes=0)) == 2
    assert _run(lambda cfg: None, lambda: JobConfig(call_timeout_s=0)) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 2 and "--episodes must be > 0" in err[0] and "--call-timeout" in err[1]


def test_interrupt_failure_refusal_and_report_have_their_exit_statuses(capsys):
    def interrupt(cfg):
        raise KeyboardInterrupt

    def fail(cfg):
        raise RuntimeError("the trainer went away")

    def refuse(cfg):
        raise LookupError("no such backend option")

    assert _run(interrupt, interrupted=lambda cfg: "partial results are in runs/x") == 130
    assert "interrupted; partial results are in runs/x" in capsys.readouterr().err
    assert _run(fail, failed=lambda cfg: "(resume with --run-dir runs/x)") == 1
    assert "job failed: the trainer went away (resume with --run-dir runs/x)" in capsys.readouterr().err
    assert _run(refuse, refused=(LookupError,)) == 2
    with pytest.raises(LookupError):  # neither refused nor a failure: a bug, with its traceback
        _run(refuse)
    assert _run(lambda cfg: 3, report=lambda cfg, result: result - 2) == 1
    assert _run(lambda cfg: 3) == 0


def _headroom(*argv: str):
    from agentic_exec.cli import build_parser
    from experiments.headroom_cli import config_from_args

    return config_from_args(build_parser().parse_args(["headroom", *argv]))


def test_headroom_options_are_its_config_fields_in_their_text_forms(tmp_path):
    from experiments.headroom import HeadroomConfig, command_line, diffusion_policy

    cfg = _headroom(
        "--tasks",
        "libero_object:0-1,libero_spatial:3",
        "--settings",
        "standard",
        "--supervisors",
        "always-execute,oracle",
        "--episodes",
        "4",
        "--references",
        str(tmp_path),
        "--run-dir",
        str(tmp_path / "run"),
        "--diffusion-checkpoint",
        "policies/diffusion",
        "--recovery",
        '{"gripper": "as-before"}',
    )
    defaults = HeadroomConfig()
    assert cfg.recovery == {"gripper": "as-before"} and defaults.recovery == {}
    assert cfg.tasks == {"libero_object": [0, 1], "libero_spatial": [3]} and cfg.episodes == 4
    assert (cfg.settings, cfg.supervisors) == (["standard"], ["always-execute", "oracle"])
    assert cfg.frozen == [*defaults.frozen, diffusion_policy("policies/diffusion")]
    assert (cfg.references_dir, cfg.run_dir) == (tmp_path, tmp_path / "run")
    # The report's command line gives the same measurement back.
    again = _headroom(*shlex.split(command_line(cfg))[2:], "--run-dir", str(cfg.run_dir))
    assert again == cfg
    frozen = _headroom("--frozen", "a=scripted", "--frozen", "b=scripted,recover=false").frozen
    assert [f.spec() for f in frozen] == ["a=scripted", "b=scripted,recover=false"]


def test_a_bad_headroom_option_is_a_usage_error(capsys):
    with pytest.raises(SystemExit) as info:
        _headroom("--tasks", "0-2")
    assert info.value.code == 2 and "start with a suite" in capsys.readouterr().err

"""`agentic-exec rollout`: command-line front end of sim_worker.rollout."""

from __future__ import annotations

import argparse
from pathlib import Path

from agentic_exec.suites import SUITES, parse_task_range
from sim_worker.disturbance import DisturbanceConfig


def add_parser(subparsers) -> argparse.ArgumentParser:
    p = subparsers.add_parser(
        "rollout",
        help="run LIBERO episodes with actions from an action server",
        description="Run LIBERO episodes in parallel workers with actions from an action server (one is started "
        "unless --policy-server is given), print a per-task success table and write a run directory "
        "(config.json, episodes.jsonl, episodes/*.npz, summary.json, success.png).",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    add_rollout_options(p)
    p.add_argument("--episodes", type=int, default=_field("episodes")[0], help=_field("episodes")[1])
    p.add_argument(
        "--supervisor",
        metavar="POLICY",
        help="supervise execution with an agentic policy: always-execute, threshold, a checkpoint path, or oracle "
        "(a diagnostic on privileged simulator facts, docs/oracle.md)",
    )
    p.add_argument("--supervisor-server", metavar="HOST:PORT", help="use a running supervisor (with --supervisor)")
    p.add_argument(
        "--references",
        type=Path,
        help="reference libraries for q_global (default ./references when it exists)",
    )
    return p


def _field(name: str) -> tuple[object, str]:
    """(default, help) of a RolloutConfig field: the one source of both."""
    from sim_worker.rollout import RolloutConfig

    info = RolloutConfig.model_fields[name]
    return info.get_default(call_default_factory=True), (info.description or "").replace("%", "%%")


def add_rollout_options(p: argparse.ArgumentParser, *, optional_episode_files: bool = True) -> None:
    """Options shared by every command that runs episodes; defaults and help from RolloutConfig.

    `optional_episode_files=False` leaves out --no-save-episodes, for commands that build their
    output from the episode files (collect-references, record-demos)."""
    p.add_argument("--suite", default=_field("suite")[0], choices=SUITES, help="LIBERO suite")
    p.add_argument("--tasks", default="0-9", help="task indices: '0-9', '0,3,7' or 'all'")
    p.add_argument("--disturb", action="store_true", help="inject one 5-step U(-3,3) action disturbance per episode")
    window = _field("disturbance")[0].window
    p.add_argument(
        "--disturb-window",
        default=f"{window[0]},{window[1]}",
        metavar="START,END",
        help="fractions of the step budget between which the disturbance starts",
    )
    for flag, name, kind in (("--workers", "workers", int), ("--seed", "seed", int)):
        default, help_text = _field(name)
        p.add_argument(flag, type=kind, default=default, help=help_text)
    p.add_argument("--policy-server", metavar="HOST:PORT|URL", help=_field("policy_server")[1])
    p.add_argument("--backend", default=_field("backend")[0], help=_field("backend")[1])
    p.add_argument(
        "--option", action="append", default=[], metavar="KEY=VALUE", help="backend option, repeatable (e.g. noise=0)"
    )
    p.add_argument("--run-dir", type=Path, help="output directory (default runs/<time>-<command>-<suite>)")
    p.add_argument("--call-timeout", type=float, default=_field("call_timeout_s")[0], help=_field("call_timeout_s")[1])
    p.add_argument(
        "--reconnect", type=float, default=_field("reconnect_s")[0], metavar="SECONDS", help=_field("reconnect_s")[1]
    )
    p.add_argument("--max-steps", type=int, help="step budget per episode (default: the suite's, e.g. 220)")
    if optional_episode_files:
        p.add_argument("--no-save-episodes", action="store_true", help="skip the per-episode .npz files")
        p.add_argument("--save-facts", action="store_true", help=_field("save_facts")[1])
    p.add_argument("--no-progress", action="store_true", help="no progress bar")


def rollout_config_from_args(args, default_name: str = "rollout"):
    """A RolloutConfig from parsed options; raises ValueError (TaskSelectionError) on bad input."""
    from services.action_server.cli import parse_options
    from sim_worker.rollout import RolloutConfig
    from sim_worker.run_dir import default_run_dir

    start, _, end = args.disturb_window.partition(",")
    run_dir = args.run_dir or default_run_dir(default_name, args.suite)
    return RolloutConfig(
        suite=args.suite,
        tasks=parse_task_range(args.tasks),
        episodes=getattr(args, "episodes", 1),
        disturbance=DisturbanceConfig(
            enabled=args.disturb,
            window=(float(start), float(end or 1.0)),
            jitter=getattr(args, "jitter", 0.0),
            placement=getattr(args, "placement_jitter", 0.0),
        ),
        workers=args.workers,
        policy_server=args.policy_server,
        backend=args.backend,
        backend_options=parse_options(args.option),
        seed=args.seed,
        run_dir=run_dir,
        call_timeout_s=args.call_timeout,
        reconnect_s=args.reconnect,
        save_episodes=not getattr(args, "no_save_episodes", False),
        save_facts=getattr(args, "save_facts", False),
        max_steps=args.max_steps,
        supervisor=getattr(args, "supervisor", None),
        supervisor_server=getattr(args, "supervisor_server", None),
        references_dir=_references_dir(args),
    )


#: RolloutConfig fields whose flag is not --field-name (the config errors name the flags).
ROLLOUT_FLAGS = {"call_timeout_s": "--call-timeout"}


def run_rollout_job(name: str, run_name: str, args, build, work, report, model) -> int:
    """`run_job` for a command that runs episodes to make something of them (collect-references,
    record-demos): `build(rollout)` is its config (a `model`) around the RolloutConfig of the
    options (its run directory runs/<time>-`run_name`-<suite> unless --run-dir), `work(cfg)` the
    job, `report(cfg, result)` its table and exit status."""
    from agentic_exec.job_cli import run_job
    from sim_worker.rollout import RolloutConfig, RolloutError

    return run_job(
        name,
        lambda: build(rollout_config_from_args(args, default_name=run_name)),
        work,
        report,
        models=(RolloutConfig, model),
        flags=ROLLOUT_FLAGS,
        failures=(RolloutError, ValueError),
        interrupted=lambda cfg: f"the episodes so far are in {cfg.rollout.run_dir}",
    )


def _references_dir(args) -> Path | None:
    given = getattr(args, "references", None)
    if given is not None:
        if not given.is_dir():
            raise ValueError(f"--references {given}: no such directory")
        return given
    default = Path("references")
    return default if getattr(args, "supervisor", None) and default.is_dir() else None


def run(args) -> int:
    from agentic_exec.job_cli import report_console, run_job
    from agentic_exec.policy import BackendError
    from sim_worker.report import plot_success, print_report
    from sim_worker.rollout import RolloutConfig, RolloutError, run_rollout
    from sim_worker.run_dir import RunDir

    def report(cfg, summary) -> int:
        plot_success(summary, cfg.run_dir / "success.png")
        print_report(summary, report_console(), RunDir(cfg.run_dir).read_episodes())
        return 0 if summary["episodes"] else 1

    return run_job(
        "rollout",
        lambda: rollout_config_from_args(args),
        lambda cfg: run_rollout(cfg, progress=not args.no_progress),
        report,
        models=(RolloutConfig,),
        flags=ROLLOUT_FLAGS,
        refused=(BackendError,),  # the action server started here refused its backend options
        failures=(RolloutError,),
        interrupted=lambda cfg: f"partial results are in {cfg.run_dir}",
    )

"""`agentic-exec headroom`: how much an agentic policy could add on top of each frozen policy.

For each frozen policy (a backend with options) and each setting (standard, disturbance) it runs
the same paired episodes of the chosen tasks under always-execute, the threshold rule and the
oracle (a diagnostic on privileged facts, docs/oracle.md), then writes `docs/results/headroom.md`:
success with 95% Wilson intervals, the paired difference against always-execute
(`experiments/evaluation.py`), the recoveries and how the failures ended (`EpisodeRecord.failure`),
plus a per-task table and a bar plot.

It is a preset of `agentic-exec eval` (`eval_config`): the same grid runner
(`experiments.grid`), so every rollout has its own run directory under the headroom run
directory (`<frozen>/<setting>/<supervisor>/<suite>`), finished episodes are never run again and
the same command with the same `--run-dir` picks up an interrupted run; eval's Table I, labels
and Figure 6 are written into the run directory as well.
"""

from __future__ import annotations

import json
import time
from collections import Counter
from pathlib import Path
from typing import Any

from pydantic import Field

from agentic_exec.config import Config
from agentic_exec.contract import DEFAULT_SUPERVISORS, POLICY_NAMES
from experiments.grid import (
    SETTINGS,
    WALL_FILE,
    EvalConfig,
    FrozenPolicy,
    format_tasks,
    load_episodes,
    parse_tasks,
    supervisor_name,
)
from sim_worker.oracle import FAILURES

#: The frozen policies measured by default (a diffusion checkpoint adds a third).
DEFAULT_FROZEN = ("scripted=scripted", "scripted-no-recovery=scripted,recover=false")
DEFAULT_TASKS = "libero_spatial:0-2,libero_object:0-2"


class HeadroomConfig(Config):
    """A headroom measurement."""

    frozen: list[FrozenPolicy] = Field(default_factory=lambda: [FrozenPolicy.parse(s) for s in DEFAULT_FROZEN])
    """Frozen policies, measured one after the other: NAME=BACKEND[,KEY=VALUE...] each, the option
    repeated for several (they replace the defaults)."""
    tasks: dict[str, list[int]] = Field(default_factory=lambda: parse_tasks(DEFAULT_TASKS))
    """Suite -> task indices: SUITE:TASKS[,SUITE:TASKS...], e.g. libero_object:0-2."""
    episodes: int = Field(default=20, ge=1)
    """Episodes per task (initial states 0 .. episodes-1), the same for every supervisor."""
    settings: list[str] = Field(default_factory=lambda: list(SETTINGS))
    """"standard" and/or "disturbance" (one 5-step action disturbance per episode), comma-separated."""
    supervisors: list[str] = Field(default_factory=lambda: list(DEFAULT_SUPERVISORS))
    """Agentic policies compared, comma-separated; the first is the baseline of the paired differences."""
    seed: int = 0
    """Base seed: initial states, disturbances and the frozen policies' noise follow from it."""
    workers: int = Field(default=1, ge=0)
    """Simulation worker processes per rollout; 0 runs in this process."""
    max_steps: int | None = Field(default=None, gt=0)
    """Step budget override (smoke tests); None: the suites' budgets."""
    recovery: dict[str, Any] = Field(default_factory=dict)
    """RecoveryConfig fields for every supervisor, e.g. {"gripper": "as-before", "skip_pushed": true}:
    gripper "as-before" (as the policy had it at the target step; default "open", the paper's),
    skip_pushed (rollback targets from before a push), posture "joints" (return the joint posture
    too; default "pose"), retry_horizon, repair_horizon, repair_fallback (docs/method.md, Recovery)."""
    references_dir: Path | None = None
    """Reference libraries for the threshold rule's q_global; None: q_global stays 1 (the command
    takes ./references when there is one)."""
    run_dir: Path = Field(default_factory=lambda: Path("runs") / time.strftime("%Y%m%d-%H%M%S-headroom"))
    """Where every rollout's run directory goes; give the same one again to resume."""
    output: Path = Path("docs/results/headroom.md")
    """The Markdown table written at the end (a .png and a .json next to it)."""

    def check(self) -> list[str]:
        problems = [f"unknown setting {s!r}: use {' or '.join(SETTINGS)}" for s in self.settings if s not in SETTINGS]
        names = [f.name for f in self.frozen]
        if len(set(names)) != len(names) or not names:
            problems.append(f"frozen policy names must be unique and at least one: {names}")
        if not self.supervisors or not self.tasks or not all(self.tasks.values()):
            problems.append("need at least one supervisor and one task")
        # Checked up front, so that a typo does not fail the run hours in.
        from services.action_server.backend import check_backend

        for frozen in self.frozen:
            try:
                check_backend(frozen.backend)
            except ValueError as exc:
                problems.append(f"frozen policy {frozen.name}: {exc}")
        unknown = [s for s in self.supervisors if s not in POLICY_NAMES and not Path(s).is_file()]
        if unknown:
            problems.append(f"unknown supervisors {unknown}: use {', '.join(POLICY_NAMES)} or a checkpoint file")
        from sim_worker.rollout import recovery_problems

        return problems + recovery_problems(self.recovery)


def eval_config(cfg: HeadroomConfig):
    """The `agentic-exec eval` grid this headroom measurement is (`experiments.grid.EvalConfig`)."""
    return EvalConfig(
        frozen=cfg.frozen,
        suites=list(cfg.tasks),
        tasks=format_tasks(cfg.tasks),
        episodes=cfg.episodes,
        settings=cfg.settings,
        supervisors=cfg.supervisors,
        seed=cfg.seed,
        workers=cfg.workers,
        max_steps=cfg.max_steps,
        recovery=cfg.recovery,
        references_dir=cfg.references_dir,
        run_dir=cfg.run_dir,
    )


def run_headroom(cfg: HeadroomConfig, progress: bool = True) -> dict:
    """Run (or resume) the headroom grid as `agentic-exec eval` does (its Table I and Figure 6
    land in the run directory too) and write the headroom report; returns the summary (also
    written as JSON next to the report)."""
    from experiments.eval_report import run_eval

    cfg.run_dir.mkdir(parents=True, exist_ok=True)
    (cfg.run_dir / "headroom_config.json").write_text(json.dumps(cfg.model_dump(mode="json"), indent=2) + "\n")
    grid = eval_config(cfg)
    run_eval(grid, progress=progress)
    # The grid's wall time over every invocation on this run directory, eval's or headroom's, so a
    # resumed run (or a report of an eval run's episodes) states the whole cost.
    spent = float((cfg.run_dir / WALL_FILE).read_text())
    summary = summarize(cfg, load_episodes(grid), spent)
    write_report(cfg, summary)
    return summary


def summarize(cfg: HeadroomConfig, episodes: dict[tuple[str, str, str], list[dict]], wall_s: float) -> dict:
    """Rows per (frozen policy, setting, supervisor): `evaluation.compare`'s figures on the
    episodes every supervisor finished, plus failure counts and per-task successes."""
    from experiments.evaluation import compare

    rows = []
    for frozen in cfg.frozen:
        for setting in cfg.settings:
            by_supervisor = {
                sup: episodes.get((frozen.name, setting, supervisor_name(sup)), []) for sup in cfg.supervisors
            }
            compared = compare({setting: by_supervisor}, baseline=cfg.supervisors[0])
            common = set.intersection(*({r["episode_id"] for r in eps} for eps in by_supervisor.values()))
            for row in compared:
                kept = [r for r in by_supervisor[row["policy"]] if r["episode_id"] in common]
                failures = Counter(r.get("failure") or "unclassified" for r in kept if not r["success"])
                per_task = Counter(f"{r['suite']}/{r['task_index']}" for r in kept if r["success"])
                tasks = sorted({f"{r['suite']}/{r['task_index']}" for r in kept})
                rows.append(
                    {
                        **row,
                        "frozen": frozen.name,
                        "supervisor": row["policy"],
                        "failures": dict(failures),
                        "per_task": {
                            t: [per_task[t], sum(f"{r['suite']}/{r['task_index']}" == t for r in kept)] for t in tasks
                        },
                    }
                )
    return {
        "config": cfg.model_dump(mode="json"),
        "rows": rows,
        "wall_s": wall_s,
        "generated": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()),
    }


def _pct(x: float) -> str:
    return f"{x * 100:.0f}%"


def _failures(counts: dict[str, int]) -> str:
    order = [*FAILURES, "unclassified"]
    return ", ".join(f"{k} {counts[k]}" for k in order if counts.get(k)) or "-"


def markdown(cfg: HeadroomConfig, summary: dict, command: str) -> str:
    """The report: the headroom table, the per-task table, what the columns mean."""
    from experiments.evaluation import format_delta

    rows = summary["rows"]
    tasks = ", ".join(f"{suite} {','.join(map(str, t))}" for suite, t in cfg.tasks.items())
    frozen = "; ".join(f"**{f.name}**: {f.describe()}" for f in cfg.frozen)
    base = cfg.supervisors[0]
    lines = [
        "# Headroom: what a supervisor can add on top of each frozen policy",
        "",
        f"Tasks {tasks}; {cfg.episodes} episodes per task (initial states 0-{cfg.episodes - 1}), seed {cfg.seed}"
        + (f", step budget {cfg.max_steps}" if cfg.max_steps else ", the suites' step budgets")
        + (f", rollbacks with {json.dumps(cfg.recovery)}" if cfg.recovery else "")
        + f". Frozen policies: {frozen}. Generated {summary['generated']} in {summary['wall_s'] / 60:.0f} min "
        "(all runs on its run directory) by",
        "",
        "```bash",
        command,
        "```",
        "",
        "Every supervisor runs the same episodes (initial state, disturbance schedule and the frozen policy's seed "
        f"follow from the seed), so the difference against {base} is paired. The **oracle** reads privileged "
        "simulator facts (docs/oracle.md): it is a diagnostic that bounds what an agentic policy can add with "
        "these recovery mechanisms, not something a deployment can run. Intervals are 95% (Wilson for a rate, "
        "Agresti-Min for a paired difference). Failures: how the failed episodes ended "
        "(`EpisodeRecord.failure`): budget = the step budget ran out while the policy was at work, stalled = it "
        "ran out with the arm standing still, dropped / missed_grasp / misplaced = the last grasp slipped out, "
        "closed on nothing, or was let go off the target, fell = an object fell off the table, reset = the "
        "supervisor ended the episode.",
        "",
        f"| frozen policy | setting | supervisor | success | rate [95% CI] | vs {base} [95% CI] "
        "| retry/repair/reset | failures |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        delta = format_delta(r, 0)
        rec = r["recoveries"]
        lines.append(
            f"| {r['frozen']} | {r['setting']} | {r['supervisor']} | {r['successes']}/{r['episodes']} "
            f"| {_pct(r['rate'])} [{_pct(r['ci'][0])}, {_pct(r['ci'][1])}] | {delta} "
            f"| {rec['RETRY']}/{rec['REPAIR']}/{rec['RESET']} | {_failures(r['failures'])} |"
        )
    all_tasks = sorted({t for r in rows for t in r["per_task"]})
    lines += [
        "",
        "Successes per task:",
        "",
        "| frozen policy | setting | supervisor | " + " | ".join(all_tasks) + " |",
        "|---|---|---|" + "---|" * len(all_tasks),
    ]
    for r in rows:
        cells = [f"{r['per_task'][t][0]}/{r['per_task'][t][1]}" if t in r["per_task"] else "-" for t in all_tasks]
        lines.append(f"| {r['frozen']} | {r['setting']} | {r['supervisor']} | " + " | ".join(cells) + " |")
    lines += ["", f"![success per frozen policy, setting and supervisor]({cfg.output.with_suffix('.png').name})", ""]
    return "\n".join(lines)


def command_line(cfg: HeadroomConfig) -> str:
    """The command that regenerates `cfg`'s report (defaults left out)."""
    defaults = HeadroomConfig(run_dir=cfg.run_dir)
    parts = ["agentic-exec headroom"]
    extra = cfg.frozen[len(defaults.frozen) :]
    if cfg.frozen[: len(defaults.frozen)] == defaults.frozen and len(extra) <= 1 and all(map(_is_diffusion, extra)):
        parts += [f"--diffusion-checkpoint {f.options['checkpoint']}" for f in extra]
    else:  # --frozen replaces the defaults
        parts += [f"--frozen {f.spec()}" for f in cfg.frozen]
    if cfg.tasks != defaults.tasks:
        parts.append(f"--tasks {format_tasks(cfg.tasks)}")
    for name, flag in (("episodes", "--episodes"), ("seed", "--seed"), ("workers", "--workers")):
        if getattr(cfg, name) != getattr(defaults, name):
            parts.append(f"{flag} {getattr(cfg, name)}")
    if cfg.settings != defaults.settings:
        parts.append("--settings " + ",".join(cfg.settings))
    if cfg.supervisors != defaults.supervisors:
        parts.append("--supervisors " + ",".join(cfg.supervisors))
    if cfg.max_steps:
        parts.append(f"--max-steps {cfg.max_steps}")
    if cfg.recovery:
        parts.append(f"--recovery '{json.dumps(cfg.recovery)}'")
    if cfg.references_dir:
        parts.append(f"--references {cfg.references_dir}")
    if cfg.output != defaults.output:
        parts.append(f"--output {cfg.output}")
    return " ".join(parts)


def diffusion_policy(checkpoint: Path | str) -> FrozenPolicy:
    """The frozen policy `--diffusion-checkpoint` adds: backend `diffusion` serving that checkpoint."""
    return FrozenPolicy(name="diffusion", backend="diffusion", options={"checkpoint": str(checkpoint)})


def _is_diffusion(policy: FrozenPolicy) -> bool:
    return "checkpoint" in policy.options and policy == diffusion_policy(policy.options["checkpoint"])


def write_report(cfg: HeadroomConfig, summary: dict) -> None:
    from experiments.evaluation import plot_comparison

    cfg.output.parent.mkdir(parents=True, exist_ok=True)
    cfg.output.write_text(markdown(cfg, summary, command_line(cfg)))
    cfg.output.with_suffix(".json").write_text(json.dumps(summary, indent=1) + "\n")
    bars = [{**r, "setting": f"{r['frozen']}\n{r['setting']}", "policy": r["supervisor"]} for r in summary["rows"]]
    groups = len({r["setting"] for r in bars})
    title = "success with 95% CI, paired episodes"
    plot_comparison(bars, cfg.output.with_suffix(".png"), title, figsize=(max(7.0, 2.2 * groups), 4.5))

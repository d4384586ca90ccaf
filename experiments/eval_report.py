"""`agentic-exec eval`: run the evaluation grid (`experiments.grid`) and write its report into
the run directory, from the stored episodes alone:

    table1.md, table1.csv, table1.json     Table I (`experiments.table_one`)
    labels.jsonl                            one degradation label per non-EXECUTE decision
    figure6.png, figure6.json               Figure 6 (`experiments.degradations`)
    table3/4, figure3/5/7, report.html      the analyses and the HTML page (`experiments.report`)

`write_report` reads only the run directory (and the training runs the config names), so
`agentic-exec report` rebuilds the report without simulating.
"""

from __future__ import annotations

import json
import logging
import shlex
import time
from pathlib import Path

from agentic_exec.logs import NOTICE
from experiments.grid import WALL_FILE, EvalConfig, cell_dir, cell_episodes, cells, supervisor_name

log = logging.getLogger(__name__)


def command_line(cfg: EvalConfig) -> str:
    """The command that runs (or resumes) `cfg`'s evaluation (defaults left out)."""
    defaults = EvalConfig(run_dir=cfg.run_dir)
    parts = ["agentic-exec eval"]
    if cfg.frozen != defaults.frozen:
        parts += [f"--frozen {f.spec()}" for f in cfg.frozen]
    if cfg.suites != defaults.suites and ":" not in cfg.tasks:
        parts.append("--suites " + ",".join(cfg.suites))
    if cfg.tasks != defaults.tasks:
        parts.append(f"--tasks {cfg.tasks}")
    for name in ("episodes", "seed", "workers", "max_steps", "delta_steps", "training_window"):
        if getattr(cfg, name) != getattr(defaults, name):
            parts.append(f"--{name.replace('_', '-')} {getattr(cfg, name)}")
    for name in ("settings", "supervisors"):
        if getattr(cfg, name) != getattr(defaults, name):
            parts.append(f"--{name} " + ",".join(getattr(cfg, name)))
    if cfg.recovery:
        parts.append(f"--recovery '{json.dumps(cfg.recovery)}'")
    if cfg.references_dir:
        parts.append(f"--references {cfg.references_dir}")
    parts += [f"--training {shlex.quote(spec)}" for spec in cfg.training]
    if cfg.adopt:
        parts.append("--adopt " + ",".join(map(str, cfg.adopt)))
    parts.append(f"--run-dir {cfg.run_dir}")
    return " ".join(parts)


def write_report(cfg: EvalConfig) -> dict:
    """Table I, Figure 6, the analyses (`experiments.report`: Tables III, IV, Figures 3, 5, 7) and
    report.html of the episodes `cfg.run_dir` holds; returns a summary (the table, Figure 6's
    data, the label count, the report's path, the files written)."""
    from experiments import degradations, report, table_one
    from experiments.grid import covered, load_episodes
    from sim_worker.disturbance import DisturbanceConfig

    episodes = load_episodes(cfg)
    supervisors = [supervisor_name(s) for s in cfg.supervisors]
    generated = time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime())
    wall = cfg.run_dir / WALL_FILE
    table = table_one.build(
        episodes,
        [f.name for f in cfg.frozen],
        cfg.settings,
        supervisors,
        cfg.selection(),
        cfg.episodes,
        generated,
        covered(cfg),
    )
    table["wall_s"] = float(wall.read_text()) if wall.exists() else 0.0
    table_one.write(table, cfg.run_dir, command_line(cfg))
    labelled = []
    for cell in cells(cfg):
        frozen, setting, sup, suite = cell
        directory = cell_dir(cfg.run_dir, frozen.name, setting, sup, suite)
        labelled.append((frozen.name, setting, supervisor_name(sup), directory, cell_episodes(cfg, cell)))
    labels = degradations.label_rows(labelled, DisturbanceConfig().duration)
    figure = degradations.write(labels, cfg.run_dir)
    files = ["table1.md", "table1.csv", "table1.json", degradations.LABELS_FILE, degradations.FIGURE_DATA]
    files.append(degradations.FIGURE)
    analysed = report.write_analyses(cfg)
    html = report.write_html(cfg, generated, table["wall_s"])
    return {
        "table": table,
        "figure6": figure,
        "labels": len(labels),
        "episodes_without_file": analysed["episodes_without_file"],
        "report": str(html),
        "files": [str(cfg.run_dir / f) for f in [*files, *analysed["files"], html.name]],
    }


def run_eval(cfg: EvalConfig, progress: bool = True, until=None) -> dict:
    """Run (or resume) the grid, then write the report; `summary["complete"]` says whether every
    planned episode is finished (False when `until` stopped it; the report then covers the
    episodes every supervisor finished so far)."""
    from experiments.adopt import adopt
    from experiments.grid import run_grid, write_config

    write_config(cfg)
    adopted = adopt(cfg)
    for line in adopted:
        log.info("%s", line, extra=NOTICE)
    complete = run_grid(cfg, progress=progress, until=until)
    return {**write_report(cfg), "complete": complete, "adopted": adopted}


def report_path(cfg: EvalConfig) -> Path:
    return cfg.run_dir / "table1.md"

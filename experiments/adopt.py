"""Another run's episodes as cells of an `eval` grid (`agentic-exec eval --adopt RUN`): a train
run's paired evaluation, or the cells of another `eval` run directory.

`agentic-exec train` ends with a paired evaluation of its learned policy and its baselines on
the episodes `eval` plans too (initial states 0 .., seeds from the same base seed), in rollout
directories of the grid's own format (RUN/eval/<setting>/<policy>/). Adopting copies them into
the grid's cells, so a Table I gets its learned row and its baselines without simulating them a
second time. A directory is adopted only into a cell that holds no episodes yet and whose
rollout would have the same identity (suite, seed, disturbance, frozen policy and its options,
recovery, step budget, reference libraries); the learned policy's cell is the supervisor whose
checkpoint file has the run's policy.safetensors bytes, wherever it lies.

An `eval` run directory (one with eval_config.json) gives its cells the same way, each to the
cell with its rollout's identity and supervisor (a checkpoint matched by its bytes): a grid run
in parts, by suite or on two machines, becomes one table without copying directories by hand.
"""

from __future__ import annotations

import hashlib
import json
import shutil
from pathlib import Path

from experiments.grid import (
    CONFIG_FILE,
    POLICY_NAMES,
    Cell,
    EvalConfig,
    cell_dir,
    cell_rollout,
    supervisor_name,
    supervisor_target,
)
from sim_worker.rollout import RUN_IDENTITY

#: The train run's directory of its learned policy's evaluation (the others are named by baseline).
LEARNED = "learned"
#: What must agree between the adopted rollout and the cell's: a resumed run's identity but for the
#: supervisor (matched by its checkpoint's bytes), and the frozen policy's backend.
IDENTITY = (*(k for k in RUN_IDENTITY if k != "supervisor"), "backend")


def _is_train_run(run: Path) -> bool:
    return (run / "policy.safetensors").is_file() and (run / "eval").is_dir()


def _is_grid(run: Path) -> bool:
    return (run / CONFIG_FILE).is_file()


def adopt_problems(runs: list[Path], run_dir: Path | None = None) -> list[str]:
    """What is wrong with `--adopt`: a directory that is neither a finished train run nor an
    `eval` run directory, or the grid's own directory."""
    problems = []
    for run in runs:
        if run_dir is not None and _same_dir(run, run_dir):
            problems.append(f"adopt {run}: that is this grid's own run directory")
        elif not (_is_train_run(run) or _is_grid(run)):
            problems.append(
                f"adopt {run}: not a finished train run (no policy.safetensors and eval/ in it) "
                f"and not an eval run directory (no {CONFIG_FILE})"
            )
    return problems


def _digest(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def _same_dir(a: str | Path | None, b: str | Path | None) -> bool:
    if a is None or b is None:
        return a is None and b is None
    return Path(a).resolve() == Path(b).resolve()


def _supervisor(cfg: EvalConfig, who: str, suite: str) -> str | None:
    """The grid's supervisor spec for a rollout's supervisor `who` on `suite` (a fixed policy's
    name, or `sha256:<digest>` of its checkpoint), or None."""
    if not who.startswith("sha256:"):
        return who if who in cfg.supervisors else None
    for spec in cfg.supervisors:
        target = Path(supervisor_target(spec, suite))
        if target.suffix == ".safetensors" and target.is_file() and "sha256:" + _digest(target) == who:
            return spec
    return None


def _sources(run: Path) -> list[tuple[Path, str, dict, str]]:
    """(rollout directory, setting, its config.json, its supervisor as `_supervisor` takes it) for
    every rollout with episodes that `run` offers; a checkpoint that is not on this machine is
    named as it was."""
    from sim_worker.run_dir import RunDir

    train = _is_train_run(run)
    if train:
        learned = "sha256:" + _digest(run / "policy.safetensors")
        dirs = [(d, d.parent.name) for d in sorted((run / "eval").glob("*/*")) if d.is_dir()]
    else:
        dirs = [(d, d.parent.parent.name) for d in sorted(run.glob("*/*/*/*")) if d.is_dir()]
    out = []
    for d, setting in dirs:
        source = RunDir(d)
        if not source.episodes_log.exists() or not source.config.exists():
            continue
        settings = json.loads(source.config.read_text())
        if train:
            who = learned if d.name == LEARNED else d.name
        else:
            who = str(settings.get("supervisor", ""))
            if who not in POLICY_NAMES and Path(who).is_file():
                who = "sha256:" + _digest(Path(who))
        out.append((d, setting, settings, who))
    return out


def _cell(cfg: EvalConfig, source: dict, setting: str, supervisor: str) -> tuple[Cell | None, str]:
    """The cell an adopted rollout (its config.json `source`) goes to, or None and why not."""
    suite = source.get("suite")
    if suite not in cfg.selection():
        return None, f"suite {suite} is not evaluated"
    for frozen in cfg.frozen:
        cell = (frozen, setting, supervisor, suite)
        now = cell_rollout(cfg, cell).to_dict()
        changed = [k for k in IDENTITY if source.get(k) != now[k]]
        if not _same_dir(source.get("references_dir"), now["references_dir"]):
            changed.append("references_dir")
        if not changed:
            return cell, ""
        if source.get("backend") == frozen.backend and source.get("backend_options") == frozen.options:
            return None, f"other settings than frozen policy {frozen.name}'s cell ({', '.join(changed)})"
    return None, "no frozen policy with its backend and options"


def adopt(cfg: EvalConfig) -> list[str]:
    """Copy every adoptable rollout of `cfg.adopt`'s runs into its empty cell; one line per
    rollout saying what happened. ValueError when a run's rollouts fit none of the grid's cells."""
    from sim_worker.run_dir import RunDir

    lines = []
    for run in cfg.adopt:
        fitted, skipped = 0, []
        for source_dir, setting, settings, who in _sources(run):
            if setting not in cfg.settings:
                continue
            supervisor = _supervisor(cfg, who, settings.get("suite", ""))
            if supervisor is None:
                what = "its checkpoint" if who.startswith("sha256:") else repr(who)
                skipped.append(f"{source_dir}: no supervisor of this grid is {what}")
                continue
            cell, why = _cell(cfg, settings, setting, supervisor)
            if cell is None:
                skipped.append(f"{source_dir}: {why}")
                continue
            fitted += 1
            frozen, _, _, suite = cell
            target = RunDir(cell_dir(cfg.run_dir, frozen.name, setting, supervisor, suite))
            if target.episodes_log.exists():
                continue  # adopted before, or run here: either way the grid's own now
            shutil.copytree(source_dir, target.path, dirs_exist_ok=True)
            # the source's settings (save_facts among them) with the cell's supervisor spelling, which
            # the resume check compares
            moved = {**settings, "supervisor": supervisor_target(supervisor, suite), "run_dir": str(target.path)}
            target.config.write_text(json.dumps({**moved, "adopted_from": str(source_dir)}, indent=2) + "\n")
            episodes = len(target.episodes_log.read_text().splitlines())
            lines.append(f"{source_dir}: {episodes} episodes adopted as {supervisor_name(supervisor)} / {setting}")
        if not fitted:
            raise ValueError(f"adopt {run}: none of its rollouts fits this grid: " + "; ".join(skipped))
        lines += [f"not adopted: {s}" for s in skipped]
    return lines

"""The evaluation grid of `agentic-exec eval` (and its preset `agentic-exec headroom`): frozen
policy x setting x supervisor x suite, every cell a rollout of the same paired episodes.

Every supervisor runs the same episodes: initial states 0 .. episodes-1 of every task, and the
episode seeds (disturbance schedule, the frozen policy's noise) follow from `seed`
(`sim_worker.episode.episode_seed`), whatever runs them. Each cell is one rollout run directory
(`sim_worker.run_dir`):

    <run_dir>/eval_config.json                              the EvalConfig
    <run_dir>/wall_s.txt                                    wall time over every invocation
    <run_dir>/<frozen>/<setting>/<supervisor>/<suite>/      a rollout: config.json, episodes.jsonl,
                                                            episodes/*.npz (with oracle_facts), summary.json

`run_rollout` resumes a directory that holds episodes (finished episodes are never run again),
so the same command with the same `--run-dir` continues a stopped run. Everything the reports
read comes from these files (`load_episodes`, `quality_replay.replay_run`) and the training runs
`training` names, so they can be rebuilt without simulating (`agentic-exec report`).
"""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Any

from pydantic import Field

from agentic_exec.config import Config
from agentic_exec.contract import ALWAYS_EXECUTE, DEFAULT_SUPERVISORS, POLICY_NAMES
from agentic_exec.suites import SUITES, check_suite, init_state_of, parse_task_range

#: The frozen policy `eval` measures by default: the scripted expert without self-recovery.
DEFAULT_EVAL_FROZEN = ("scripted-no-recovery=scripted,recover=false",)
CONFIG_FILE = "eval_config.json"
WALL_FILE = "wall_s.txt"


#: The settings of the paper's Table I.
SETTINGS = ("standard", "disturbance")


class FrozenPolicy(Config):
    """One frozen policy: a name for the table, the action-server backend and its options."""

    name: str = Field(min_length=1)
    backend: str = Field(min_length=1)
    options: dict[str, Any] = Field(default_factory=dict)

    @classmethod
    def parse(cls, spec: str) -> FrozenPolicy:
        """ "NAME=BACKEND[,KEY=VALUE...]", e.g. "diffusion=diffusion,checkpoint=ckpt/policy.safetensors"."""
        from services.action_server.cli import parse_options

        name, sep, rest = spec.partition("=")
        backend, *pairs = rest.split(",")
        if not sep or not name.strip() or not backend.strip():
            raise ValueError(f"frozen policy {spec!r} is not NAME=BACKEND[,KEY=VALUE...]")
        return cls(name=name.strip(), backend=backend.strip(), options=parse_options(pairs))

    def spec(self) -> str:
        """The NAME=BACKEND[,KEY=VALUE...] form `parse` reads."""
        options = "".join(f",{k}={str(v).lower() if isinstance(v, bool) else v}" for k, v in self.options.items())
        return f"{self.name}={self.backend}{options}"

    def describe(self) -> str:
        options = ", ".join(f"{k}={str(v).lower() if isinstance(v, bool) else v}" for k, v in self.options.items())
        return f"`{self.backend}`" + (f" ({options})" if options else "")


def format_tasks(tasks: dict[str, list[int]]) -> str:
    """The text `parse_tasks` reads for `tasks`."""
    return ",".join(f"{suite}:{','.join(map(str, indices))}" for suite, indices in tasks.items())


def parse_tasks(text: str) -> dict[str, list[int]]:
    """ "libero_spatial:0-2,libero_object:0-2" (or "libero_spatial:0,3") -> {suite: [indices]}."""
    out: dict[str, list[int]] = {}
    suite = None
    for part in text.split(","):
        part = part.strip()
        if ":" in part:
            suite, _, part = part.partition(":")
            suite = check_suite(suite.strip())
        if suite is None:
            raise ValueError(f"task selection {text!r}: start with a suite, e.g. libero_spatial:0-2")
        out.setdefault(suite, [])
        out[suite] = sorted(set(out[suite]) | set(parse_task_range(part)))
    return out


def supervisor_name(spec: str) -> str:
    """The name of a supervisor in tables and its directory: a fixed policy's name, NAME of
    NAME=PATH, or the stem of a checkpoint PATH."""
    if spec in POLICY_NAMES:
        return spec
    name, sep, path = spec.partition("=")
    return name.strip() if sep else Path(spec).stem


#: In a checkpoint path, the suite's name: one learned policy per suite in one column.
SUITE_FIELD = "{suite}"


def supervisor_target(spec: str, suite: str | None = None) -> str:
    """What the rollout's supervisor is: a fixed policy's name or a checkpoint path, with
    `SUITE_FIELD` replaced by `suite` (policies/{suite}.safetensors: one checkpoint per suite)."""
    if spec in POLICY_NAMES:
        return spec
    name, sep, path = spec.partition("=")
    path = path.strip() if sep else spec
    return path.replace(SUITE_FIELD, suite) if suite is not None else path


def supervises(spec: str, suite: str) -> bool:
    """Whether `spec` has cells on `suite`: a fixed policy everywhere, a checkpoint where its file
    (for this suite) exists."""
    return spec in POLICY_NAMES or Path(supervisor_target(spec, suite)).is_file()


def parse_selection(suites: list[str], tasks: str) -> dict[str, list[int]]:
    """Suite -> task indices: `tasks` ("all", "0-2", "0,3") for every suite of `suites`, or per
    suite "SUITE:TASKS[,SUITE:TASKS...]" (then `suites` is not used). TaskSelectionError on a bad one."""
    if ":" not in tasks:
        return {check_suite(s): parse_task_range(tasks) for s in suites}
    return parse_tasks(tasks)


class EvalConfig(Config):
    """An evaluation: every frozen policy x setting x supervisor x suite on the same paired episodes."""

    frozen: list[FrozenPolicy] = Field(default_factory=lambda: [FrozenPolicy.parse(s) for s in DEFAULT_EVAL_FROZEN])
    """Frozen policies: NAME=BACKEND[,KEY=VALUE...] each (e.g. diffusion=diffusion,checkpoint=policies/diffusion),
    the option repeated for several (they replace the default, the scripted expert without self-recovery)."""
    suites: list[str] = Field(default_factory=lambda: list(SUITES))
    """LIBERO suites, comma-separated (libero_10 is the paper's LIBERO-Long)."""
    tasks: str = "all"
    """Task indices of every suite ("all", "0-2", "0,3,7"), or per suite SUITE:TASKS[,SUITE:TASKS...]
    (e.g. libero_spatial:0-2,libero_goal:5; then --suites is not needed)."""
    episodes: int = Field(default=10, ge=1)
    """Paired episodes per task (initial states 0 .. episodes-1), the same for every supervisor."""
    settings: list[str] = Field(default_factory=lambda: list(SETTINGS))
    """"standard" and/or "disturbance" (one 5-step action disturbance per episode), comma-separated."""
    supervisors: list[str] = Field(default_factory=lambda: list(DEFAULT_SUPERVISORS))
    """Supervisors, comma-separated: always-execute (the "w/o" column), threshold, oracle (a diagnostic on
    privileged facts, docs/oracle.md), oracle-push (the oracle that also rolls back right after each push),
    or a learned checkpoint PATH (named by its file's stem) or NAME=PATH; {suite} in PATH is the suite's
    name (NAME=runs/suite-{suite}/policy.safetensors: one policy per suite in one column; a suite without
    its file has no cells of it)."""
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
    """Reference libraries for q_global (the threshold rule's, and the report's replayed scores); None:
    q_global stays 1 (the command takes ./references when there is one)."""
    run_dir: Path = Field(default_factory=lambda: Path("runs") / time.strftime("%Y%m%d-%H%M%S-eval"))
    """Where every rollout's run directory and the report go; give the same one again to resume."""
    delta_steps: int = Field(default=10, ge=1)
    """Table III: nominal steps after each decision at which the change of q_local and q_global is
    measured (10 = the quality window, so q_local's window then holds only later steps)."""
    training: list[str] = Field(default_factory=list)
    """Figure 5: training runs, LABEL=RUN[,RUN...] each (train run directories, one per seed), the
    option repeated for several configurations; none: the report has no Figure 5."""
    training_window: int = Field(default=1, ge=1)
    """Figure 5: metrics rows (trainer updates or DAgger rounds) in each run's running mean."""
    adopt: list[Path] = Field(default_factory=list)
    """Train run directories whose paired evaluation, or other `eval` run directories whose cells,
    become this grid's cells instead of being run again (docs/evaluation.md): RUN/eval/<setting>/learned
    goes to the supervisor whose checkpoint has the run's policy.safetensors bytes, a baseline to that
    baseline, another grid's cell to the cell of its supervisor; only into empty cells with the same
    suite, seed, frozen policy, recovery and reference libraries."""

    def selection(self) -> dict[str, list[int]]:
        """Suite -> task indices (`parse_selection` of suites and tasks)."""
        return parse_selection(self.suites, self.tasks)

    def check(self) -> list[str]:
        problems = [f"unknown setting {s!r}: use {' or '.join(SETTINGS)}" for s in self.settings if s not in SETTINGS]
        if not self.settings:
            problems.append("need at least one setting")
        from sim_worker.rollout import recovery_problems

        problems += recovery_problems(self.recovery)
        try:
            if not self.selection():
                problems.append("need at least one suite")
        except ValueError as exc:  # TaskSelectionError too
            problems.append(str(exc))
        names = [f.name for f in self.frozen]
        if len(set(names)) != len(names) or not names:
            problems.append(f"frozen policy names must be unique and at least one: {names}")
        from services.action_server.backend import check_backend

        for frozen in self.frozen:
            try:
                check_backend(frozen.backend)
            except ValueError as exc:
                problems.append(f"frozen policy {frozen.name}: {exc}")
        if not self.supervisors:
            problems.append("need at least one supervisor")
        try:
            suites = list(self.selection())
        except ValueError:
            suites = []
        unknown = [s for s in self.supervisors if not any(supervises(s, suite) for suite in suites)]
        if unknown and suites:
            problems.append(
                f"unknown supervisors {unknown}: use {', '.join(POLICY_NAMES)}, a checkpoint file or NAME=PATH "
                f"(a PATH with {SUITE_FIELD} needs the file of at least one suite: {', '.join(suites)})"
            )
        sup_names = [supervisor_name(s) for s in self.supervisors]
        if len(set(sup_names)) != len(sup_names):
            problems.append(f"supervisor names must be unique (name checkpoints NAME=PATH): {sup_names}")
        from experiments.adopt import adopt_problems

        return problems + training_problems(self.training) + adopt_problems(self.adopt, self.run_dir)

    def baseline(self) -> str | None:
        """The supervisor of the "w/o" column: always-execute when it runs."""
        return ALWAYS_EXECUTE if ALWAYS_EXECUTE in self.supervisors else None


def training_runs(specs: list[str]) -> dict[str, list[Path]]:
    """Figure 5's configurations: label -> train run directories (`learning_curves.parse_runs`)."""
    from experiments.learning_curves import parse_runs

    return dict(parse_runs(spec) for spec in specs)


def training_problems(specs: list[str]) -> list[str]:
    """What is wrong with `training`: a spec of another form, a run without checkpoints/metrics.jsonl."""
    from experiments.learning_curves import parse_runs

    problems = []
    for spec in specs:
        try:
            label, runs = parse_runs(spec)
        except ValueError as exc:
            problems.append(f"training {exc}")
            continue
        missing = [str(r) for r in runs if not (r / "checkpoints" / "metrics.jsonl").is_file()]
        if missing:
            problems.append(f"training {label}: no checkpoints/metrics.jsonl in {', '.join(missing)} (train run dirs?)")
    return problems


#: One cell of the grid: (frozen policy, setting, supervisor spec, suite).
Cell = tuple[FrozenPolicy, str, str, str]


def cells(cfg: EvalConfig) -> list[Cell]:
    """The grid in the order it runs: frozen policy, setting, supervisor, suite (a checkpoint
    with {suite} only on the suites it has a file for)."""
    selection = cfg.selection()
    return [
        (f, s, sup, suite)
        for f in cfg.frozen
        for s in cfg.settings
        for sup in cfg.supervisors
        for suite in selection
        if supervises(sup, suite)
    ]


def covered(cfg: EvalConfig) -> dict[str, list[str]]:
    """Supervisor name -> the suites it has cells on."""
    return {supervisor_name(s): [suite for suite in cfg.selection() if supervises(s, suite)] for s in cfg.supervisors}


def cell_dir(run_dir: Path, frozen: str, setting: str, supervisor: str, suite: str) -> Path:
    """A cell's rollout run directory (`supervisor`: the spec or its name)."""
    return run_dir / frozen / setting / supervisor_name(supervisor) / suite


def planned_ids(cfg: EvalConfig, suite: str) -> list[str]:
    """The episode ids of a suite's planned episodes, in plan order (the same in every cell)."""
    from sim_worker.episode import EpisodeSpec, episode_seed

    return [
        EpisodeSpec(suite, t, init_state_of(e), episode_seed(cfg.seed, suite, t, e)).episode_id
        for t in cfg.selection()[suite]
        for e in range(cfg.episodes)
    ]


def cell_episodes(cfg: EvalConfig, cell: Cell) -> list[dict]:
    """The finished, planned episodes of a cell (episodes.jsonl rows) in plan order, whatever
    else its directory holds."""
    from sim_worker.run_dir import RunDir

    frozen, setting, supervisor, suite = cell
    rows = RunDir(cell_dir(cfg.run_dir, frozen.name, setting, supervisor, suite)).read_episodes()
    by_id: dict[str, dict] = {}
    for r in rows:
        by_id.setdefault(r["episode_id"], r)
    return [by_id[e] for e in planned_ids(cfg, suite) if e in by_id]


def load_episodes(cfg: EvalConfig) -> dict[tuple[str, str, str], list[dict]]:
    """(frozen name, setting, supervisor name) -> finished planned episodes, from the run
    directory alone (no simulation): what every report reads."""
    out: dict[tuple[str, str, str], list[dict]] = {}
    for cell in cells(cfg):
        frozen, setting, supervisor, _ = cell
        out.setdefault((frozen.name, setting, supervisor_name(supervisor)), []).extend(cell_episodes(cfg, cell))
    return out


def run_grid(cfg: EvalConfig, progress: bool = True, until=None) -> bool:
    """Run every cell's missing episodes, resuming what the run directory holds, with one
    progress bar over all episodes (with an ETA). Returns True when every planned episode is
    finished; `until()`, asked after each finished episode, stops the run early when it
    returns True (the episodes finished so far are kept, a later call continues)."""
    from tqdm import tqdm

    from sim_worker.rollout import run_rollout

    cfg.run_dir.mkdir(parents=True, exist_ok=True)
    selection = cfg.selection()
    grid = cells(cfg)
    total = sum(len(selection[c[3]]) * cfg.episodes for c in grid)
    done = [len(cell_episodes(cfg, c)) for c in grid]
    bar = tqdm(total=total, initial=sum(done), desc="eval", unit="ep", disable=not progress, dynamic_ncols=True)
    stopped = False

    def finished() -> bool:
        nonlocal stopped
        bar.update(1)
        stopped = until is not None and until()
        return stopped

    t0 = time.perf_counter()
    try:
        for cell, finished_before in zip(grid, done, strict=True):
            frozen, setting, supervisor, suite = cell
            if finished_before == len(selection[suite]) * cfg.episodes:
                continue
            bar.set_postfix_str(f"{frozen.name} / {setting} / {supervisor_name(supervisor)} / {suite}")
            rollout = cell_rollout(cfg, cell)
            run_rollout(rollout, progress=False, until=finished)
            if stopped:
                break
    finally:
        bar.close()
        add_wall_time(cfg.run_dir / WALL_FILE, time.perf_counter() - t0)
    return not stopped


def cell_rollout(cfg: EvalConfig, cell: Cell):
    """The RolloutConfig that runs (or resumes) a cell's episodes."""
    from sim_worker.disturbance import DisturbanceConfig
    from sim_worker.rollout import RolloutConfig

    frozen, setting, supervisor, suite = cell
    return RolloutConfig(
        suite=suite,
        tasks=cfg.selection()[suite],
        episodes=cfg.episodes,
        workers=cfg.workers,
        backend=frozen.backend,
        backend_options=frozen.options,
        seed=cfg.seed,
        disturbance=DisturbanceConfig(enabled=setting == "disturbance"),
        supervisor=supervisor_target(supervisor, suite),
        recovery=cfg.recovery,
        references_dir=cfg.references_dir,
        max_steps=cfg.max_steps,
        save_episodes=True,
        save_facts=True,
        run_dir=cell_dir(cfg.run_dir, frozen.name, setting, supervisor, suite),
    )


def add_wall_time(path: Path, seconds: float) -> float:
    """Add `seconds` to the total kept in `path` (every invocation on a run directory); the total."""
    spent = float(path.read_text()) if path.exists() else 0.0
    spent += seconds
    path.write_text(f"{spent:.1f}\n")
    return spent


def write_config(cfg: EvalConfig) -> None:
    cfg.run_dir.mkdir(parents=True, exist_ok=True)
    (cfg.run_dir / CONFIG_FILE).write_text(json.dumps(cfg.model_dump(mode="json"), indent=2) + "\n")


def read_config(run_dir: Path) -> EvalConfig:
    """The EvalConfig a run directory was made with (its run_dir set to where it is now)."""
    values = json.loads((run_dir / CONFIG_FILE).read_text())
    return EvalConfig(**{**values, "run_dir": run_dir})

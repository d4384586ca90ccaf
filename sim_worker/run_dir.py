"""The run directory every command that runs episodes writes, and the one place its file names
are defined.

    <run>/config.json       the settings of the run
    <run>/episodes.jsonl    one JSON line per finished episode (EpisodeRecord.summary())
    <run>/episodes/*.npz    per-episode arrays (EpisodeRecord.save)
    <run>/summary.json      aggregated results
    <run>/success.png       the success plot
`train` adds training_curve.png, metrics.jsonl, checkpoints/ and tensorboard/.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from datetime import datetime
from pathlib import Path


def default_run_dir(command: str, suite: str) -> Path:
    """runs/<time>-<command>-<suite>."""
    return Path("runs") / f"{datetime.now():%Y%m%d-%H%M%S}-{command}-{suite}"


def episode_file_name(suite: str, task_index: int, init_state: int, seed: int) -> str:
    """<suite>_t<task>_i<init>_s<seed>.npz"""
    return f"{suite}_t{task_index:02d}_i{init_state:02d}_s{seed}.npz"


@dataclass(frozen=True)
class RunDir:
    path: Path

    def __post_init__(self) -> None:
        object.__setattr__(self, "path", Path(self.path))

    @property
    def config(self) -> Path:
        return self.path / "config.json"

    @property
    def episodes_log(self) -> Path:
        return self.path / "episodes.jsonl"

    @property
    def episodes(self) -> Path:
        return self.path / "episodes"

    @property
    def summary(self) -> Path:
        return self.path / "summary.json"

    @property
    def success_plot(self) -> Path:
        return self.path / "success.png"

    def sub(self, name: str) -> RunDir:
        return RunDir(self.path / name)

    def episode_file(self, row: dict) -> Path:
        """The .npz of an episodes.jsonl row."""
        return self.episodes / episode_file_name(row["suite"], row["task_index"], row["init_state"], row["seed"])

    def create(self) -> RunDir:
        self.path.mkdir(parents=True, exist_ok=True)
        return self

    def read_episodes(self) -> list[dict]:
        if not self.episodes_log.exists():
            return []
        return [json.loads(line) for line in self.episodes_log.read_text().splitlines() if line.strip()]

    def write_json(self, path: Path, data: dict) -> None:
        """Atomic (temp file + rename)."""
        tmp = path.with_suffix(path.suffix + ".tmp")
        tmp.write_text(json.dumps(jsonable(data), indent=2))
        os.replace(tmp, path)


def jsonable(value):
    if isinstance(value, dict):
        return {k: jsonable(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [jsonable(v) for v in value]
    if isinstance(value, Path):
        return str(value)
    return value

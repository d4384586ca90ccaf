"""Resuming an interrupted `train-policy diffusion` run.

Next to every checkpoint it writes during training, the run saves what the next step needs
(`resume.pt`): the raw weights, the optimizer's and the EMA's state, the random generators of
the sampler and of torch (the diffusion noise), the step and the training time spent. Started
again on the same --out with the same settings, training continues from there: with the same
number of threads, the steps that follow are bit for bit those an uninterrupted run takes, and the
time limit counts the time of every part. The file is removed when training ends; the same
command on a finished run then has nothing left to do (`finished_summary`), so it neither trains
again nor overwrites the checkpoint.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path

import torch

from agentic_exec.config import setting_changes
from services.backends.diffusion.policy import CONFIG_FILE

#: The file in --out that holds an unfinished run's state.
RESUME_FILE = "resume.pt"
#: The file a finished run writes last.
SUMMARY_FILE = "train_summary.json"

#: Settings that may change between the parts of one run: they do not decide what is learned.
FREE_SETTINGS = ("out", "threads", "save_every_s", "resume")


class ResumeError(ValueError):
    """A resume file that cannot continue this run; the message says what to do."""


@dataclass
class TrainingState:
    step: int
    elapsed_s: float
    network: dict
    optimizer: dict
    ema: dict
    rng: dict
    torch_rng: torch.Tensor
    settings: dict


def save_state(out: Path, state: TrainingState) -> None:
    """Write `out/resume.pt` (a temporary name, then renamed, so a kill leaves the previous one)."""
    payload = {
        "step": state.step,
        "elapsed_s": state.elapsed_s,
        "network": state.network,
        "optimizer": state.optimizer,
        "ema": state.ema,
        # JSON text: numpy's generator state holds integers wider than torch's loader accepts
        "rng": json.dumps(state.rng),
        "torch_rng": state.torch_rng,
        "settings": json.dumps(state.settings, sort_keys=True),
    }
    tmp = out / f".{RESUME_FILE}.{os.getpid()}.tmp"
    torch.save(payload, tmp)
    os.replace(tmp, out / RESUME_FILE)


def load_state(out: Path, settings: dict) -> TrainingState | None:
    """The state of an interrupted run in `out`, or None when there is none. Raises ResumeError
    when it was trained with other settings than `settings` (the TrainPolicyConfig's dict)."""
    path = out / RESUME_FILE
    if not path.is_file():
        return None
    try:
        payload = torch.load(path, map_location="cpu", weights_only=True)
        saved = json.loads(payload["settings"])
    except Exception as e:  # a truncated or foreign file: say which and how to go on
        first = str(e).splitlines()[0] if str(e) else type(e).__name__
        raise ResumeError(f"{path}: not a readable resume file ({first}); delete it or pass --no-resume") from e
    detail = setting_changes(saved, settings, FREE_SETTINGS)
    if detail:
        raise ResumeError(
            f"{out} holds a training interrupted at step {payload['step']} with other settings ({detail}): "
            "run it again with those settings to resume it, --no-resume to start over, or another --out"
        )
    return TrainingState(
        step=int(payload["step"]),
        elapsed_s=float(payload["elapsed_s"]),
        network=payload["network"],
        optimizer=payload["optimizer"],
        ema=payload["ema"],
        rng=json.loads(payload["rng"]),
        torch_rng=payload["torch_rng"],
        settings=saved,
    )


def finished_summary(out: Path, settings: dict) -> dict | None:
    """The summary of a training that finished in `out` with `settings`, or None when `out` holds
    no finished one. Raises ResumeError when it finished with other settings (or with settings
    it did not record), since training again would overwrite that checkpoint."""
    path = out / SUMMARY_FILE
    if not path.is_file() or (out / RESUME_FILE).is_file():
        return None
    try:
        summary = json.loads(path.read_text())
        saved = json.loads((out / CONFIG_FILE).read_text())["notes"]["train"]
    except (OSError, ValueError, KeyError, TypeError) as e:
        raise ResumeError(
            f"{out} holds a finished training whose settings cannot be read ({type(e).__name__}: {e}): "
            "--no-resume trains over it, or choose another --out"
        ) from e
    detail = setting_changes(saved, settings, FREE_SETTINGS)
    if detail:
        raise ResumeError(
            f"{out} holds a training that finished with other settings ({detail}): --no-resume trains over it, "
            "or choose another --out"
        )
    return summary


def kept_losses(log_path: Path, step: int) -> list[float]:
    """The losses of steps 1 ... `step` in losses.jsonl, which is rewritten to hold only those
    (steps after the last saved state are trained again)."""
    if not log_path.is_file():
        return []
    rows = []
    for line in log_path.read_text().splitlines():
        try:
            row = json.loads(line)
        except json.JSONDecodeError:  # the line a kill cut short
            continue
        if row.get("step", step + 1) <= step:
            rows.append(row)
    log_path.write_text("".join(json.dumps(r) + "\n" for r in rows))
    return [r["loss"] for r in rows]

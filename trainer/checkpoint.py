"""Trainer checkpoints: everything a restarted trainer needs to go on where it stopped.

One directory per policy version, `<dir>/v<version:06d>/`, holding
- `policy.safetensors`: the actor-critic with its observation normaliser and header
  (agentic_exec.method.network; the same file a supervisor loads);
- `optimizer.safetensors`: Adam's per-parameter tensors, and its scalar state in the header;
- `state.json`: generation, version, counters, the numpy and torch RNG states, and per worker
  the sequence number of the last episode an update consumed.
Written into a temporary directory and renamed into place, so a trainer killed mid-write leaves
either the whole checkpoint or none. The newest `keep` are kept. Never pickle.
"""

from __future__ import annotations

import json
import os
import shutil
from dataclasses import asdict, dataclass, field
from pathlib import Path

import safetensors.torch
import torch

from agentic_exec.method.network import ActorCritic, CheckpointMeta, load_checkpoint, save_checkpoint

POLICY_FILE, OPTIMIZER_FILE, STATE_FILE = "policy.safetensors", "optimizer.safetensors", "state.json"


@dataclass
class TrainerState:
    """The counters and bookkeeping of a trainer (JSON-able)."""

    generation: int = 0
    version: int = 0
    decisions: int = 0
    episodes: int = 0
    updates: int = 0
    dropped: dict[str, int] = field(default_factory=dict)
    consumed: dict[str, int] = field(default_factory=dict)
    numpy_rng: dict = field(default_factory=dict)
    wall_s: float = 0.0


def save(
    directory: Path,
    network: ActorCritic,
    meta: CheckpointMeta,
    optimizer,
    state: TrainerState,
    torch_rng: torch.Generator,
    keep: int = 3,
) -> Path:
    """Write checkpoint v<state.version> under `directory` atomically; prune to the newest `keep`."""
    directory.mkdir(parents=True, exist_ok=True)
    final = directory / f"v{state.version:06d}"
    tmp = directory / f".v{state.version:06d}.{os.getpid()}.tmp"
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir()
    save_checkpoint(network, meta, tmp / POLICY_FILE)
    tensors, scalars = _flatten_optimizer(optimizer.state_dict())
    tensors["torch_rng"] = torch_rng.get_state()
    safetensors.torch.save_file(tensors, str(tmp / OPTIMIZER_FILE), metadata={"optimizer": json.dumps(scalars)})
    (tmp / STATE_FILE).write_text(json.dumps(asdict(state), indent=1))
    if final.exists():
        shutil.rmtree(final)
    os.replace(tmp, final)
    for old in checkpoints(directory)[:-keep]:
        shutil.rmtree(old, ignore_errors=True)
    return final


def checkpoints(directory: Path) -> list[Path]:
    """Complete checkpoints under `directory`, oldest first."""
    if not directory.is_dir():
        return []
    return sorted(p for p in directory.glob("v[0-9]*") if (p / STATE_FILE).is_file())


def load(path: Path, optimizer_factory) -> tuple[ActorCritic, CheckpointMeta, object, TrainerState, torch.Tensor]:
    """Read a checkpoint written by `save`: (network, meta, optimizer, state, torch RNG state)."""
    network, meta = load_checkpoint(path / POLICY_FILE)
    network.train()
    optimizer = optimizer_factory(network)
    with safetensors.safe_open(str(path / OPTIMIZER_FILE), framework="pt") as f:
        scalars = json.loads(f.metadata()["optimizer"])
        tensors = {k: f.get_tensor(k) for k in f.keys()}  # noqa: SIM118 (safe_open is not a dict)
    optimizer.load_state_dict(_unflatten_optimizer(tensors, scalars))
    state = TrainerState(**json.loads((path / STATE_FILE).read_text()))
    return network, meta, optimizer, state, tensors["torch_rng"]


def _flatten_optimizer(state_dict: dict) -> tuple[dict[str, torch.Tensor], dict]:
    tensors, scalars = {}, {"param_groups": state_dict["param_groups"], "state": {}}
    for index, entry in state_dict["state"].items():
        scalars["state"][str(index)] = {}
        for key, value in entry.items():
            if torch.is_tensor(value):
                tensors[f"state/{index}/{key}"] = value.detach().cpu().contiguous()
            else:
                scalars["state"][str(index)][key] = value
    return tensors, scalars


def _unflatten_optimizer(tensors: dict[str, torch.Tensor], scalars: dict) -> dict:
    state: dict[int, dict] = {int(i): dict(v) for i, v in scalars["state"].items()}
    for name, value in tensors.items():
        if name.startswith("state/"):
            _, index, key = name.split("/", 2)
            state.setdefault(int(index), {})[key] = value
    return {"state": state, "param_groups": scalars["param_groups"]}

"""An interrupted `train-policy diffusion` run resumes to the policy an uninterrupted run trains."""

from __future__ import annotations

import json
import logging

import pytest
import safetensors.torch
import torch

from agentic_exec.demos import save_demos
from services.backends.diffusion import train as train_module
from services.backends.diffusion.resume import RESUME_FILE, ResumeError
from services.backends.diffusion.settings import TrainPolicyConfig
from services.backends.diffusion.train import train_policy
from tests.fakes import scene_demo

TINY = {"channels": (8, 16), "step_embed_dim": 8, "kernel_size": 3}
STEPS = 12


@pytest.fixture(scope="module")
def demos(tmp_path_factory):
    root = tmp_path_factory.mktemp("resume")
    return save_demos(root / "demo.hdf5", [scene_demo(30), scene_demo(24, shift=0.2)], {})


def config(demos, out, **kw) -> TrainPolicyConfig:
    values = dict(demos=[demos], out=out, steps=STEPS, warmup_steps=3, batch_size=16, **TINY, threads=1)
    return TrainPolicyConfig(**{**values, "time_limit_s": 1e6, **kw})


def interrupt_at(monkeypatch, step: int) -> None:
    """A Ctrl-C when the schedule is asked for the learning rate of `step` (between two steps)."""
    real = train_module.learning_rate

    def learning_rate(cfg, at, progress):
        if at == step:
            raise KeyboardInterrupt
        return real(cfg, at, progress)

    monkeypatch.setattr(train_module, "learning_rate", learning_rate)


def weights(out) -> dict[str, torch.Tensor]:
    return safetensors.torch.load_file(str(out / "model.safetensors"))


def logged(out) -> list[dict]:
    return [json.loads(line) for line in (out / "losses.jsonl").read_text().splitlines()]


@pytest.fixture(scope="module")
def uninterrupted(demos, tmp_path_factory):
    out = tmp_path_factory.mktemp("whole") / "policy"
    summary = train_policy(config(demos, out), progress=False)
    return out, summary


def test_a_run_stopped_by_ctrl_c_resumes_to_the_same_weights_and_losses(demos, uninterrupted, tmp_path, monkeypatch):
    whole, whole_summary = uninterrupted
    out = tmp_path / "policy"
    interrupt_at(monkeypatch, 5)
    with pytest.raises(KeyboardInterrupt):
        train_policy(config(demos, out), progress=False)
    assert (out / RESUME_FILE).is_file() and len(logged(out)) == 5
    assert json.loads((out / "config.json").read_text())["notes"]["steps_done"] == 5
    monkeypatch.undo()

    summary = train_policy(config(demos, out, save_every_s=60.0), progress=False)  # a free setting
    assert summary["steps"] == whole_summary["steps"] == STEPS
    assert not (out / RESUME_FILE).exists()
    assert [r["step"] for r in logged(out)] == list(range(1, STEPS + 1))
    assert [r["loss"] for r in logged(out)] == [r["loss"] for r in logged(whole)]
    resumed, reference = weights(out), weights(whole)
    assert resumed.keys() == reference.keys()
    for key, tensor in reference.items():
        assert torch.equal(resumed[key], tensor), key


def test_a_killed_run_resumes_from_its_last_periodic_state_and_drops_the_later_log_lines(
    demos, uninterrupted, tmp_path, monkeypatch
):
    whole, _ = uninterrupted
    out = tmp_path / "policy"
    # a state after every step, then a stop inside step 8's batch (nothing saved on the way out)
    real_gather = train_module.WindowSampler.gather
    calls = {"n": 0}

    def gather(self, rows, restart=None, offsets=None):
        calls["n"] += 1
        if calls["n"] == 8:
            raise KeyboardInterrupt
        return real_gather(self, rows, restart, offsets)

    monkeypatch.setattr(train_module.WindowSampler, "gather", gather)
    with pytest.raises(KeyboardInterrupt):
        train_policy(config(demos, out, save_every_s=1e-9), progress=False)
    monkeypatch.undo()
    # what a kill leaves: log lines past the saved state, the last one cut short
    with (out / "losses.jsonl").open("a") as f:
        f.write(json.dumps({"step": 8, "loss": 9.9, "lr": 0.0, "t": 0.0}) + '\n{"step": 9, "lo')
    train_policy(config(demos, out), progress=False)
    assert [r["loss"] for r in logged(out)] == [r["loss"] for r in logged(whole)]
    for key, tensor in weights(whole).items():
        assert torch.equal(weights(out)[key], tensor), key


def test_other_settings_are_refused_with_what_changed_and_no_resume_starts_over(demos, tmp_path, monkeypatch):
    out = tmp_path / "policy"
    interrupt_at(monkeypatch, 4)
    with pytest.raises(KeyboardInterrupt):
        train_policy(config(demos, out), progress=False)
    monkeypatch.undo()
    with pytest.raises(ResumeError, match=r"interrupted at step 4 .*lr: 0.0003 then, 0.001 now.*--no-resume"):
        train_policy(config(demos, out, lr=1e-3), progress=False)
    summary = train_policy(config(demos, out, lr=1e-3, resume=False), progress=False)
    assert summary["steps"] == STEPS and len(logged(out)) == STEPS


def test_an_unreadable_resume_file_is_one_clear_error(demos, tmp_path):
    out = tmp_path / "policy"
    out.mkdir()
    (out / RESUME_FILE).write_bytes(b"not a torch file")
    with pytest.raises(ResumeError, match="not a readable resume file.*--no-resume"):
        train_policy(config(demos, out), progress=False)


def test_the_cli_resumes_and_names_the_step(demos, tmp_path, monkeypatch, capsys, caplog):
    from agentic_exec.cli import main

    out = tmp_path / "policy"
    interrupt_at(monkeypatch, 6)
    common = ["train-policy", "diffusion", "--demos", str(demos), "--out", str(out), "--steps", str(STEPS)]
    tiny = ["--channels", "[8, 16]", "--step-embed-dim", "8", "--kernel-size", "3", "--batch-size", "16"]
    assert main([*common, *tiny, "--no-progress"]) != 0
    assert "resumes" in capsys.readouterr().err
    monkeypatch.undo()
    with caplog.at_level(logging.INFO, logger=train_module.__name__):
        assert main([*common, *tiny, "--no-progress"]) == 0
    assert f"resuming {out} at step 6 of {STEPS}" in caplog.text
    assert f"trained {STEPS} steps" in capsys.readouterr().out


def test_the_same_command_on_a_finished_run_does_nothing_and_other_settings_are_refused(demos, tmp_path, caplog):
    """A finished run has no resume file: run again, it returns its summary without training or
    writing (it used to train over the checkpoint from step 0); with other settings it refuses
    and names them; --no-resume trains it again."""
    out = tmp_path / "policy"
    first = train_policy(config(demos, out), progress=False)
    files = {p.name: (p.stat().st_mtime_ns, p.read_bytes()) for p in out.iterdir()}
    with caplog.at_level(logging.INFO, logger=train_module.__name__):
        again = train_policy(config(demos, out, threads=2, save_every_s=5.0), progress=False)  # free settings
    assert again == first and "finished already (12 steps); nothing to do" in caplog.text
    assert {p.name: (p.stat().st_mtime_ns, p.read_bytes()) for p in out.iterdir()} == files
    with pytest.raises(ResumeError, match=r"finished with other settings \(steps: 12 then, 20 now\).*--no-resume"):
        train_policy(config(demos, out, steps=20), progress=False)
    longer = train_policy(config(demos, out, steps=20, resume=False), progress=False)
    assert longer["steps"] == 20 and len(logged(out)) == 20

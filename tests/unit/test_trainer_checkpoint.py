"""Trainer checkpoints: weights, optimiser, normaliser, counters and RNG come back as written;
the newest k are kept; a half-written checkpoint is never read."""

from __future__ import annotations

import numpy as np
import torch

from trainer import checkpoint
from trainer.learner import Learner
from trainer.settings import TrainerSettings


def settings(tmp_path, **kw):
    return TrainerSettings(checkpoint_dir=tmp_path, hidden=(8, 8), privileged_dim=2, keep_checkpoints=2, **kw)


def _train_a_little(learner: Learner):
    net, opt = learner.network, learner.optimizer
    obs = torch.randn(16, net.config.obs_dim)
    net.update_normalizer(obs.numpy(), np.ones((16, 2), np.float32))
    loss = net.value(obs, torch.ones(16, 2)).pow(2).mean() - net.distribution(obs).entropy().mean()
    opt.zero_grad()
    loss.backward()
    opt.step()


def test_a_checkpoint_restores_everything_with_a_new_generation(tmp_path):
    first = Learner(settings(tmp_path))
    assert (first.generation, first.version) == (1, 0)
    _train_a_little(first)
    first.state.version, first.state.decisions = 3, 123
    torch.randn(3, generator=first.torch_rng)
    first.save({"stale": 2}, {"worker-a": 17})
    expected_next = torch.randn(4, generator=_copy(first.torch_rng))

    second = Learner(settings(tmp_path))
    assert (second.generation, second.version, second.state.decisions) == (2, 3, 123)
    assert second.state.consumed == {"worker-a": 17} and second.state.dropped == {"stale": 2}
    for (name, a), b in zip(first.network.state_dict().items(), second.network.state_dict().values(), strict=True):
        assert torch.equal(a, b), name
    sa, sb = first.optimizer.state_dict()["state"], second.optimizer.state_dict()["state"]
    assert sa.keys() == sb.keys() and all(torch.equal(sa[k]["exp_avg"], sb[k]["exp_avg"]) for k in sa)
    assert torch.equal(torch.randn(4, generator=second.torch_rng), expected_next)


def _copy(generator: torch.Generator) -> torch.Generator:
    copy = torch.Generator()
    copy.set_state(generator.get_state())
    return copy


def test_only_the_newest_k_are_kept_and_temporary_directories_are_ignored(tmp_path):
    learner = Learner(settings(tmp_path))
    for version in (1, 2, 3):
        learner.state.version = version
        learner.save({}, {})
    (tmp_path / ".v000004.999.tmp").mkdir()  # a trainer killed mid-write leaves this
    (tmp_path / "v000005").mkdir()  # no state.json: incomplete
    assert [p.name for p in checkpoint.checkpoints(tmp_path)] == ["v000002", "v000003"]
    assert Learner(settings(tmp_path)).version == 3


def test_resuming_with_another_critic_size_is_one_clear_line(tmp_path, capsys):
    import pytest

    from agentic_exec.cli import main

    Learner(settings(tmp_path)).save({}, {})  # a critic input of 2, as an older task-sized run had
    with pytest.raises(ValueError, match="has a critic input of 2, the settings ask for 3"):
        Learner(TrainerSettings(checkpoint_dir=tmp_path, hidden=(8, 8), privileged_dim=3))
    args = ["trainer", "--port", "0", "--checkpoint-dir", str(tmp_path), "--hidden", "[8, 8]", "--privileged-dim", "3"]
    assert main(args) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "critic input of 2" in err[0] and "fresh --checkpoint-dir" in err[0]

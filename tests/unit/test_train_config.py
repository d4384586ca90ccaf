"""`train`'s configuration: what is refused before anything runs, and which seed goes where."""

from __future__ import annotations

import pytest
from pydantic import ValidationError

from experiments.train import TrainConfig, _train_seed, _trainer_settings


def test_a_misspelt_imitation_override_is_refused_up_front():
    with pytest.raises(ValidationError, match="imitation.*epoch"):
        TrainConfig(imitation={"epoch": 3})
    with pytest.raises(ValidationError, match="class_weight_power"):
        TrainConfig(imitation={"class_weight_power": 2.0})
    assert TrainConfig(imitation={"epochs": 3, "weight_decay": 1e-4}).imitation["epochs"] == 3


def test_the_training_seed_moves_training_only():
    same = TrainConfig(seed=4)
    assert _train_seed(same) == 4 and _trainer_settings(same, 10).seed == 4
    other = TrainConfig(seed=4, train_seed=7)
    assert _train_seed(other) == 7 and _trainer_settings(other, 10).seed == 7
    assert other.seed == 4  # evaluation episodes stay those of --seed


def test_a_zero_budget_needs_a_warm_start_to_keep():
    with pytest.raises(ValidationError, match="decisions=0 trains nothing"):
        TrainConfig(decisions=0)
    assert TrainConfig(decisions=0, warm_start="oracle").decisions == 0


def test_a_pending_window_needs_pending_labels():
    with pytest.raises(ValidationError, match="dagger_window applies to --dagger-labels oracle-pending"):
        TrainConfig(dagger_window=10)
    with pytest.raises(ValidationError):
        TrainConfig(dagger_labels="oracle-pending", dagger_window=0)
    assert TrainConfig(dagger_labels="oracle-pending", dagger_window=10).dagger_window == 10


def test_round_evaluations_need_a_warm_start():
    with pytest.raises(ValidationError, match="round_eval_episodes evaluates the warm start's students"):
        TrainConfig(round_eval_episodes=10)
    assert TrainConfig(warm_start="oracle", round_eval_episodes=10).round_eval_episodes == 10

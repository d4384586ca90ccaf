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


def test_task_specs_select_the_training_and_evaluated_tasks():
    assert TrainConfig().train_tasks == [0] and TrainConfig().task_id == "libero_spatial/0"
    assert TrainConfig(task=3).train_tasks == [3] == TrainConfig(tasks="3").train_tasks  # --task N is --tasks N
    assert TrainConfig(tasks="all").train_tasks == list(range(10))
    assert TrainConfig(tasks="0,3,7", suite="libero_object").task_id == "libero_object/0,3,7"
    held_out = TrainConfig(tasks="0-4", eval_tasks="5-9")
    assert held_out.train_tasks == [0, 1, 2, 3, 4] and held_out.evaluated_tasks == [5, 6, 7, 8, 9]
    assert held_out.task_id == "libero_spatial/0-4" and TrainConfig(tasks="0-4").evaluated_tasks == [0, 1, 2, 3, 4]


@pytest.mark.parametrize(
    ("options", "message"),
    [
        ({"tasks": "0-12"}, "tasks: bad task selection '0-12': tasks are 0-9"),
        ({"eval_tasks": "x"}, "eval_tasks: bad task selection 'x'"),
        ({"task": 1, "tasks": "0-4"}, "task=1 and tasks='0-4' disagree"),
    ],
)
def test_bad_task_specs_are_refused_up_front(options, message):
    with pytest.raises(ValidationError, match=message):
        TrainConfig(**options)


def test_a_bad_task_spec_is_one_line_and_exit_2_from_the_command(capsys):
    from agentic_exec.cli import main

    assert main(["train", "--tasks", "3-1", "--no-progress"]) == 2
    err = capsys.readouterr().err.strip()
    assert "bad task selection '3-1'" in err and "--tasks" in err and len(err.splitlines()) == 1
    assert "Traceback" not in err


def test_the_trainer_is_told_every_training_task_and_the_one_critic_size():
    from sim_worker.critic import CRITIC_DIM
    from sim_worker.env import critic_dim

    assert critic_dim() == critic_dim("libero_10", 7) == CRITIC_DIM  # no env built, the same for every task
    settings = _trainer_settings(TrainConfig(tasks="0-4,7"), critic_dim())
    assert settings.task_id == "libero_spatial/0-4,7" and settings.privileged_dim == CRITIC_DIM


def test_the_warm_start_teacher_and_the_recovery_settings_are_checked():
    from experiments.train import TrainConfig

    cfg = TrainConfig(warm_start="oracle-push", recovery={"gripper": "as-before"}, decisions=0)
    assert cfg.warm_start == "oracle-push" and cfg.recovery == {"gripper": "as-before"}
    with pytest.raises(ValueError, match="gripper"):
        TrainConfig(recovery={"gripper": "shut"})
    with pytest.raises(ValueError):
        TrainConfig(warm_start="orakel")

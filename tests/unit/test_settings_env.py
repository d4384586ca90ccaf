"""Settings from environment variables (what docker compose sets), one rule for every service."""

from __future__ import annotations

from pathlib import Path

import pytest

from trainer.settings import TrainerSettings


def test_json_fields_optional_fields_and_overrides():
    env = {
        "AGENTIC_EXEC_TRAINER_PPO": '{"batch_decisions": 64}',
        "AGENTIC_EXEC_TRAINER_HIDDEN": "[32, 32]",
        "AGENTIC_EXEC_TRAINER_LOG_DIR": "none",
        "AGENTIC_EXEC_TRAINER_PORT": "6000",
        "UNRELATED": "x",
    }
    settings = TrainerSettings.from_env(env, port=7000, seed=None)
    assert settings.ppo_config().batch_decisions == 64 and settings.hidden == (32, 32)
    assert settings.log_dir is None and settings.port == 7000 and settings.seed == 0  # None: not given
    assert TrainerSettings.from_env({"AGENTIC_EXEC_TRAINER_LOG_DIR": "tb"}).log_dir == Path("tb")


@pytest.mark.parametrize(
    "env, match",
    [
        ({"AGENTIC_EXEC_TRAINER_PROT": "1"}, "unknown setting AGENTIC_EXEC_TRAINER_PROT"),
        ({"AGENTIC_EXEC_TRAINER_PPO": "{batch"}, "must be JSON"),
        ({"AGENTIC_EXEC_TRAINER_PPO": '{"gamma": 2}'}, "gamma"),
    ],
)
def test_bad_variables_are_refused_by_name(env, match):
    with pytest.raises(ValueError, match=match):
        TrainerSettings.from_env(env)

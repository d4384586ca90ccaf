"""Episode intake: accepted whole or not at all, counted once per (worker, sequence), stale and
foreign-generation episodes dropped and counted; the rewards are the trainer's own."""

from __future__ import annotations

import struct

import numpy as np
import pytest

from agentic_exec.method.rewards import Outcome, RewardConfig, episode_rewards
from agentic_exec.tensor import encode_tensor
from agentic_exec.v1 import trainer_pb2
from trainer.intake import MAX_WORKER_ID, EpisodeIntake, EpisodeRefused, task_filter

D, P = 500, 3


def make_intake(rewards: RewardConfig | None = None, timeout: str = "bootstrap", **kw) -> EpisodeIntake:
    return EpisodeIntake(D, P, rewards or RewardConfig(), timeout, **kw)


def episode(worker="w", seq=0, n=4, version=0, generation=1, obs_dim=D, priv_dim=P, reason="success", **fields):
    n = len(fields["modes"]) if "modes" in fields else n
    message = trainer_pb2.TrainingEpisode(
        worker_id=worker,
        sequence=seq,
        episode_id=f"{worker}-{seq}",
        task_id="t/0",
        success=reason == "success",
        reason=reason,
        final_observation=encode_tensor(np.zeros(obs_dim, np.float32)),
        final_privileged=encode_tensor(np.zeros(priv_dim, np.float32)),
        steps=n * 5,
    )
    for i in range(n):
        message.decisions.add(
            nominal_step=5 * (i + 1),
            actor_observation=encode_tensor(np.full(obs_dim, i, np.float32)),
            privileged=encode_tensor(np.ones(priv_dim, np.float32)),
            mode=fields.get("mode", 0),
            log_prob=-1.386,
            value=0.1,
            policy_version=version,
            generation=generation,
        )
    if "modes" in fields:
        for d, mode in zip(message.decisions, fields["modes"], strict=True):
            d.mode = mode
    return message


def test_an_episode_is_decoded_whole():
    intake = make_intake()
    e = intake.submit(episode(n=3), generation=1, version=0)
    assert e.obs.shape == (3, D) and e.privileged.shape == (3, P) and e.modes.tolist() == [0, 0, 0]
    assert e.terminated and not e.truncated and intake.pending_decisions() == 3


def test_duplicates_are_counted_once_per_worker_and_sequence():
    intake = make_intake()
    intake.submit(episode("a", 0), 1, 0)
    intake.submit(episode("a", 1), 1, 0)
    intake.submit(episode("b", 0), 1, 0)
    for again in (episode("a", 1), episode("a", 0)):
        with pytest.raises(EpisodeRefused) as info:
            intake.submit(again, 1, 0)
        assert info.value.reason == "duplicate"
    assert intake.dropped["duplicate"] == 2 and intake.pending_decisions() == 12


def test_consumed_sequences_survive_a_restart_but_pending_ones_do_not_count():
    intake = make_intake()
    intake.submit(episode("a", 0), 1, 0)
    assert intake.take(4) is not None
    intake.submit(episode("a", 1), 1, 0)  # accepted, not yet consumed by an update
    assert intake.consumed == {"a": 0}
    restarted = make_intake(last_sequence=intake.consumed)
    with pytest.raises(EpisodeRefused, match="duplicate"):
        restarted.submit(episode("a", 0), 2, 0)


def test_other_generations_and_stale_versions_are_dropped():
    intake = make_intake(max_lag=2)
    with pytest.raises(EpisodeRefused) as info:
        intake.submit(episode(generation=1), generation=2, version=5)
    assert info.value.reason == "generation"
    with pytest.raises(EpisodeRefused) as info:
        intake.submit(episode(seq=1, version=2, generation=2), generation=2, version=5)
    assert info.value.reason == "stale"
    intake.submit(episode(seq=2, version=3, generation=2), generation=2, version=5)
    assert intake.dropped == {"duplicate": 0, "generation": 1, "stale": 1, "malformed": 0}
    assert intake.drop_stale(version=6) == 1 and intake.pending_decisions() == 0


@pytest.mark.parametrize(
    "bad",
    [
        dict(obs_dim=D - 1),
        dict(priv_dim=P + 1),
        dict(n=0),
        dict(worker=""),
        dict(mode=7),
        dict(reason="error"),  # not an EndReason: nothing to score
        dict(modes=[3, 0, 0, 0], reason="reset"),  # RESET ends an episode: it is always the last
    ],
)
def test_malformed_episodes_are_refused_whole(bad):
    intake = make_intake()
    with pytest.raises(EpisodeRefused) as info:
        intake.submit(episode(**bad), 1, 0)
    assert info.value.reason == "malformed" and intake.pending_decisions() == 0 and intake.last_sequence == {}


def test_episodes_of_other_tasks_or_absurd_sizes_are_malformed():
    intake = make_intake(task_id="libero_spatial/0-2", max_decisions=8)
    accepted = episode(n=3)
    accepted.task_id = "libero_spatial/2"
    intake.submit(accepted, 1, 0)
    for task in ("libero_spatial/3", "libero_object/0", "libero_spatial/", "libero_spatial/x", ""):
        other = episode(seq=1)
        other.task_id = task
        with pytest.raises(EpisodeRefused, match="malformed"):
            intake.submit(other, 1, 0)
    long, steps, worker = episode(seq=1, n=9), episode(seq=1), episode(worker="w" * (MAX_WORKER_ID + 1))
    steps.recovery_steps = steps.steps + 1
    for bad in (long, steps, worker):
        bad.task_id = "libero_spatial/0"
        with pytest.raises(EpisodeRefused, match="malformed"):
            intake.submit(bad, 1, 0)
    assert intake.dropped["malformed"] == 8 and intake.pending_decisions() == 3


def test_task_filter():
    assert task_filter("")("anything") and task_filter("t/0")("t/0") and not task_filter("t/0")("t/1")
    assert task_filter("custom task")("custom task") and not task_filter("custom task")("libero_spatial/0")
    spatial = task_filter("libero_spatial/all")  # every task of the suite, however many it has
    assert spatial("libero_spatial/9") and spatial("libero_spatial/89") and not spatial("libero_goal/0")
    assert not spatial("libero_spatial/-1") and not spatial("libero_spatial/1/2")


def test_take_waits_for_a_full_batch():
    intake = make_intake()
    intake.submit(episode(seq=0, n=3), 1, 0)
    assert intake.take(5) is None
    intake.submit(episode(seq=1, n=3), 1, 0)
    batch = intake.take(5)
    assert [len(e) for e in batch] == [3, 3] and intake.pending_decisions() == 0


def test_the_trainer_scores_every_episode_with_its_own_settings():
    rewards = RewardConfig(time_penalty=-0.05, retry_cost=-0.2)
    for timeout, outcome in (("bootstrap", Outcome.CUT), ("failure", Outcome.TIMEOUT)):
        intake = make_intake(rewards, timeout)
        e = intake.submit(episode(modes=[0, 1, 0, 0], reason="budget"), 1, 0)
        expected = episode_rewards([0, 1, 0, 0], outcome, rewards)
        assert e.outcome is outcome
        assert (e.terminated, e.truncated) == (outcome is Outcome.TIMEOUT, outcome is Outcome.CUT)
        np.testing.assert_array_equal(e.rewards, expected.rewards)
    success = make_intake(rewards).submit(episode(n=2), 1, 0)
    reset = make_intake(rewards).submit(episode(modes=[0, 3], reason="reset"), 1, 0)
    np.testing.assert_allclose(success.rewards, [-0.05, -0.05 + 1.0])
    np.testing.assert_allclose(reset.rewards, [-0.05, -0.05 - 0.5 - 1.0])
    assert (success.outcome, reset.outcome) == (Outcome.SUCCESS, Outcome.RESET) and reset.terminated


def test_what_an_older_supervisor_still_sends_is_ignored():
    """Supervisors once sent their own reward per decision (field 9) and terminated / truncated
    (fields 6, 7); the numbers are reserved now, and a trainer scores the episode itself."""
    message = episode(modes=[0, 0], reason="budget")
    message.MergeFromString(bytes([6 << 3, 1]))  # terminated = true: the old supervisor's reading
    for d in message.decisions:
        d.MergeFromString(bytes([9 << 3 | 5]) + struct.pack("<f", 7.0))  # reward = 7.0
    e = make_intake().submit(message, 1, 0)
    assert e.truncated and not e.terminated and e.outcome is Outcome.CUT
    np.testing.assert_array_equal(e.rewards, episode_rewards([0, 0], Outcome.CUT).rewards)


def test_the_return_chart_is_the_return_the_trainer_trains_on(tmp_path):
    from trainer.learner import Learner
    from trainer.settings import TrainerSettings

    settings = TrainerSettings(
        checkpoint_dir=tmp_path,
        hidden=(8, 8),
        privileged_dim=P,
        rewards={"time_penalty": -0.05},
        timeout="failure",
        ppo={"batch_decisions": 8, "update_epochs": 1},
    )
    learner = Learner(settings)
    intake = EpisodeIntake(D, P, learner.rewards, settings.timeout)
    episodes = [
        intake.submit(episode(seq=0, modes=[0, 0, 1, 0], reason="budget"), 1, 0),
        intake.submit(episode(seq=1, n=4), 1, 0),
    ]
    metrics = learner.update(episodes, [0])
    timeout = episode_rewards([0, 0, 1, 0], Outcome.TIMEOUT, learner.rewards).rewards.sum()
    success = episode_rewards([0, 0, 0, 0], Outcome.SUCCESS, learner.rewards).rewards.sum()
    assert metrics["charts/episode_return"] == pytest.approx((timeout + success) / 2)
    assert timeout == pytest.approx(4 * -0.05 - 0.1 - 1.0)  # the trainer's penalty, and its timeout counts as a failure

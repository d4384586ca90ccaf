"""Episode intake: accepted whole or not at all, counted once per (worker, sequence), stale and
foreign-generation episodes dropped and counted."""

from __future__ import annotations

import numpy as np
import pytest

from agentic_exec.tensor import encode_tensor
from agentic_exec.v1 import trainer_pb2
from trainer.intake import EpisodeIntake, EpisodeRefused

D, P = 500, 3


def episode(worker="w", seq=0, n=4, version=0, generation=1, obs_dim=D, priv_dim=P, **fields):
    message = trainer_pb2.TrainingEpisode(
        worker_id=worker,
        sequence=seq,
        episode_id=f"{worker}-{seq}",
        task_id="t/0",
        terminated=fields.pop("terminated", True),
        truncated=fields.pop("truncated", False),
        success=True,
        reason="success",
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
            reward=-0.02,
        )
    return message


def test_an_episode_is_decoded_whole():
    intake = EpisodeIntake(D, P)
    e = intake.submit(episode(n=3), generation=1, version=0)
    assert e.obs.shape == (3, D) and e.privileged.shape == (3, P) and e.modes.tolist() == [0, 0, 0]
    assert e.terminated and not e.truncated and intake.pending_decisions() == 3


def test_duplicates_are_counted_once_per_worker_and_sequence():
    intake = EpisodeIntake(D, P)
    intake.submit(episode("a", 0), 1, 0)
    intake.submit(episode("a", 1), 1, 0)
    intake.submit(episode("b", 0), 1, 0)
    for again in (episode("a", 1), episode("a", 0)):
        with pytest.raises(EpisodeRefused) as info:
            intake.submit(again, 1, 0)
        assert info.value.reason == "duplicate"
    assert intake.dropped["duplicate"] == 2 and intake.pending_decisions() == 12


def test_consumed_sequences_survive_a_restart_but_pending_ones_do_not_count():
    intake = EpisodeIntake(D, P)
    intake.submit(episode("a", 0), 1, 0)
    assert intake.take(4) is not None
    intake.submit(episode("a", 1), 1, 0)  # accepted, not yet consumed by an update
    assert intake.consumed == {"a": 0}
    restarted = EpisodeIntake(D, P, last_sequence=intake.consumed)
    with pytest.raises(EpisodeRefused, match="duplicate"):
        restarted.submit(episode("a", 0), 2, 0)


def test_other_generations_and_stale_versions_are_dropped():
    intake = EpisodeIntake(D, P, max_lag=2)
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
        dict(terminated=True, truncated=True),
        dict(mode=7),
    ],
)
def test_malformed_episodes_are_refused_whole(bad):
    intake = EpisodeIntake(D, P)
    with pytest.raises(EpisodeRefused) as info:
        intake.submit(episode(**bad), 1, 0)
    assert info.value.reason == "malformed" and intake.pending_decisions() == 0 and intake.last_sequence == {}


def test_take_waits_for_a_full_batch():
    intake = EpisodeIntake(D, P)
    intake.submit(episode(seq=0, n=3), 1, 0)
    assert intake.take(5) is None
    intake.submit(episode(seq=1, n=3), 1, 0)
    batch = intake.take(5)
    assert [len(e) for e in batch] == [3, 3] and intake.pending_decisions() == 0

"""The trainer service with real servers on loopback: episodes from the real episode loop
(fake environment) through a real supervisor into a real trainer, PPO updates, new versions
streamed back to the supervisor, duplicates counted once, and a trainer killed with SIGKILL
mid-training that resumes from its checkpoint with a new generation."""

from __future__ import annotations

import json
import signal
import socket
import time

import numpy as np
import pytest

from agentic_exec.processes import started_process
from agentic_exec.tensor import encode_tensor
from agentic_exec.v1 import trainer_pb2
from services.supervisor.server import SupervisorSettings, start_supervisor
from sim_worker.disturbance import DisturbanceConfig
from sim_worker.episode import EpisodeSpec, run_episode
from sim_worker.supervision import SupervisorLink
from tests.fakes import ChunkPolicy, PointEnv
from trainer.client import TrainerClient
from trainer.server import start_trainer
from trainer.settings import TrainerSettings

PPO = {"batch_decisions": 24, "update_epochs": 2, "num_minibatches": 2}


def _episode(link: SupervisorLink, seed: int) -> None:
    spec = EpisodeSpec("fake", 0, 0, seed=seed)
    run_episode(PointEnv(max_steps=30), ChunkPolicy(), spec, DisturbanceConfig(), supervisor=link, explore=True)


def _train_until(link: SupervisorLink, client: TrainerClient, version: int, first: int = 0, timeout_s=60.0) -> int:
    """Run training episodes until the trainer reaches `version`; returns how many ran."""
    deadline, n = time.monotonic() + timeout_s, 0
    while client.status().policy_version < version:
        assert time.monotonic() < deadline, f"trainer still at version {client.status().policy_version}"
        _episode(link, first + n)
        n += 1
        time.sleep(0.02)  # let the supervisor's sender hand the episode over
    return n


def _wait(predicate, timeout_s: float = 30.0, what: str = "condition") -> None:
    deadline = time.monotonic() + timeout_s
    while not predicate():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out waiting for {what}")
        time.sleep(0.05)


@pytest.fixture
def trainer(tmp_path):
    running = start_trainer(
        TrainerSettings(port=0, checkpoint_dir=tmp_path / "ckpt", privileged_dim=3, hidden=(16, 16), ppo=PPO)
    )
    yield running
    running.stop(0)


def test_episodes_flow_into_updates_and_new_versions_reach_the_supervisor(trainer, tmp_path):
    supervisor = start_supervisor(SupervisorSettings(port=0, rest_port=None, trainer=trainer.address))
    link = SupervisorLink(f"127.0.0.1:{supervisor.port}", worker_id="worker-a")
    try:
        assert supervisor.holder.name == "learned" and supervisor.holder.version == 0  # the trainer's version 0
        with TrainerClient(trainer.address) as client:
            sent = _train_until(link, client, 2)
            status = client.status()
            assert status.generation == 1 and status.decisions >= 48 and 0 < status.episodes <= sent
            _wait(lambda: supervisor.holder.version == status.policy_version, what="the supervisor to swap")
            # a retried submission of a consumed episode is counted once
            session = supervisor.registry.snapshots()[0]
            assert session.episode_id
            dup = trainer_pb2.TrainingEpisode(worker_id="worker-a", sequence=0, episode_id="again", reason="budget")
            dup.decisions.add(
                actor_observation=encode_tensor(np.zeros(500, np.float32)),
                generation=1,
                policy_version=status.policy_version,
                privileged=encode_tensor(np.zeros(3, np.float32)),
            )
            dup.final_observation.CopyFrom(encode_tensor(np.zeros(500, np.float32)))
            reply = client.submit(dup)
            assert (reply.accepted, reply.reason) == (False, "duplicate")
            assert client.status().dropped["duplicate"] == 1
    finally:
        link.close()
        supervisor.stop(0)
    ckpts = sorted(p.name for p in (tmp_path / "ckpt").glob("v*"))
    assert ckpts[-1] == f"v{status.policy_version:06d}" and len(ckpts) <= 3
    metrics = [json.loads(line) for line in (tmp_path / "ckpt" / "metrics.jsonl").read_text().splitlines()]
    assert {"losses/policy_loss", "losses/approx_kl", "charts/success_rate", "lag/version_lag"} <= metrics[-1].keys()


def test_a_supervisor_never_swaps_to_an_older_version(trainer):
    supervisor = start_supervisor(SupervisorSettings(port=0, rest_port=None, trainer=trainer.address))
    try:
        policy, _ = supervisor.holder.current()
        assert not supervisor.holder.set_if_newer(policy)  # the same version again: no swap
        assert supervisor.holder.describe()["swaps"] == 1
    finally:
        supervisor.stop(0)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.mark.slow
def test_a_killed_trainer_resumes_with_a_new_generation_and_counts_no_episode_twice(tmp_path):
    port = _free_port()
    args = ["trainer", "--port", str(port), "--checkpoint-dir", str(tmp_path / "ckpt"), "--privileged-dim", "3",
            "--hidden", "[16, 16]", "--ppo", json.dumps(PPO)]  # fmt: skip
    with started_process(*args) as (proc, address):
        supervisor = start_supervisor(SupervisorSettings(port=0, rest_port=None, trainer=address))
        link = SupervisorLink(f"127.0.0.1:{supervisor.port}", worker_id="worker-k")
        client = TrainerClient(address)
        _train_until(link, client, 2)
        # The status shows version 2 as soon as the update ends, a moment before its checkpoint is
        # renamed into place; on a loaded machine that moment is long enough for the kill to land in it.
        _wait(lambda: (tmp_path / "ckpt" / "v000002").is_dir(), what="the checkpoint of version 2")
        proc.send_signal(signal.SIGKILL)  # mid-training: no drain, no final checkpoint
        proc.wait(timeout=10)
    newest = sorted((tmp_path / "ckpt").glob("v[0-9]*"))[-1]
    saved = json.loads((newest / "state.json").read_text())
    assert saved["version"] >= 2 and saved["generation"] == 1
    with started_process(*args) as (proc, address):
        status = client.status()
        # resumed from the newest checkpoint: accepted-but-unconsumed decisions are lost, never doubled
        assert (status.generation, status.policy_version) == (2, saved["version"])
        assert (status.decisions, status.episodes) == (saved["decisions"], saved["episodes"])
        # it published its resumed weights before accepting: the supervisor swaps to generation 2
        _wait(lambda: supervisor.holder.current()[0].meta.generation == 2, what="the resumed policy")
        assert supervisor.holder.version == saved["version"]
        # an episode consumed before the kill, submitted again, is a duplicate
        consumed = saved["consumed"]["worker-k"]
        dup = trainer_pb2.TrainingEpisode(worker_id="worker-k", sequence=consumed, episode_id="again", reason="budget")
        assert client.submit(dup).reason == "duplicate"
        # episodes go on under the new generation
        _train_until(link, client, saved["version"] + 2, first=1000)
        after = client.status()
        assert after.generation == 2 and after.decisions >= saved["decisions"] + 48
        link.close()
        supervisor.stop(0)
        client.close()


def test_a_trainer_started_as_a_child_reads_relative_paths_from_the_callers_directory(tmp_path, monkeypatch):
    """`train` starts its trainer with `--checkpoint-dir <run>/checkpoints`, relative when the run
    directory is: the child must resume the warm start's checkpoint there, not look for it under
    the package root (it used to run there, started fresh, and train published an untrained policy)."""
    import safetensors.torch
    import torch

    from agentic_exec.method.network import ActorCritic, CheckpointMeta
    from trainer import checkpoint

    settings = TrainerSettings(
        port=0, checkpoint_dir=tmp_path / "run" / "checkpoints", privileged_dim=3, hidden=(16, 16)
    )
    network = ActorCritic(settings.network_config(), seed=5)
    meta = CheckpointMeta(
        network=network.config,
        policy_version=0,
        generation=1,
        decision_interval=settings.decision_interval,
        history_length=settings.history_length,
    )
    state = checkpoint.TrainerState(generation=1, decisions=123, episodes=4)
    optimizer = settings.ppo_config().optimizer(network)
    checkpoint.save(settings.checkpoint_dir, network, meta, optimizer, state, torch.Generator().manual_seed(0))
    monkeypatch.chdir(tmp_path)
    args = ["trainer", "--port", "0", "--checkpoint-dir", "run/checkpoints", "--privileged-dim", "3",
            "--hidden", "[16, 16]"]  # fmt: skip
    with started_process(*args) as (_, address), TrainerClient(address) as client:
        status = client.status()
        saved = client.save_current_policy(tmp_path / "policy.safetensors")
    assert (status.generation, status.decisions, status.episodes) == (2, 123, 4)
    served = safetensors.torch.load_file(str(saved))
    assert all(torch.equal(served[k], v) for k, v in network.state_dict().items() if not k.endswith("count"))

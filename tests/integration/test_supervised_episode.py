"""A supervised LIBERO episode end to end: action server, supervisor and worker on loopback."""

import numpy as np
import pytest

from services.action_server.client import RemoteBackend
from services.action_server.server import ServerConfig, start_server
from services.supervisor.server import SupervisorSettings, start_supervisor
from sim_worker.collect import CollectConfig, collect_references
from sim_worker.disturbance import DisturbanceConfig
from sim_worker.env import LiberoEnv, LiberoEnvConfig
from sim_worker.episode import EpisodeSpec, run_episode
from sim_worker.rollout import RolloutConfig
from sim_worker.supervision import SupervisorLink

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def loop(tmp_path_factory):
    """Action server, env, and a reference library of 3 successful expert episodes (as
    collect-references writes it) so q_global is calibrated."""
    server = start_server(ServerConfig(port=0, backend="scripted", backend_options={"noise": 0.0}))
    target = f"127.0.0.1:{server.port}"
    refs = tmp_path_factory.mktemp("refs")
    rollout = RolloutConfig(tasks=[0], workers=0, policy_server=target, run_dir=refs / "run", first_episode=1)
    (row,) = collect_references(CollectConfig(rollout=rollout, successes=3, out_dir=refs), progress=False)
    assert row["library"], row
    env = LiberoEnv(LiberoEnvConfig("libero_spatial", 0, privileged=True))
    source = RemoteBackend(target)
    yield env, source, refs
    source.close()
    env.close()
    server.stop()


def _supervised(loop, policy: str, disturbance: DisturbanceConfig):
    env, source, refs = loop
    supervisor = start_supervisor(SupervisorSettings(port=0, rest_port=None, policy=policy, references_dir=refs))
    link = SupervisorLink(f"127.0.0.1:{supervisor.port}")
    try:
        record = run_episode(env, source, EpisodeSpec("libero_spatial", 0, 0, seed=3), disturbance, supervisor=link)
        stats = supervisor.registry.stats().to_dict()
    finally:
        link.close()
        supervisor.stop(0)
    return record, stats


def test_a_disturbance_triggers_retry_and_the_rollback_reaches_its_target(loop):
    # A disturbance 40 steps in, while the expert carries the bowl: full-scale random motion.
    record, stats = _supervised(loop, "threshold", DisturbanceConfig(enabled=True, window=(40 / 220, 40 / 220)))
    assert record.disturbed_at == 40
    retries = [d for d in record.decisions if d["mode"] == "RETRY" and d["step"] >= 40]
    assert retries, f"no RETRY after the disturbance: {record.decisions}"
    moved = [d for d in retries if d.get("rollback") == "reached" and d["rollback_steps"] > 0]
    assert moved, f"no rollback that moved and reached its target: {retries}"
    assert all(d["rollback_error_m"] <= 0.01 for d in moved)
    # recovery steps are flagged, counted toward the budget, and never sent as nominal steps
    assert record.recovery.sum() == sum(d.get("rollback_steps", 0) for d in record.decisions)
    assert record.steps == len(record.recovery)
    assert stats["decisions"]["RETRY"] >= len(retries)
    # after the rollback the frozen policy drives again: nominal steps follow it
    first = moved[0]
    resume = first["step"] + 1 + first["rollback_steps"]
    assert not record.recovery[resume : resume + 5].any() and record.steps > resume


def test_always_execute_never_intervenes(loop):
    record, stats = _supervised(loop, "always-execute", DisturbanceConfig())
    assert record.success and record.decisions == [] and not record.recovery.any()
    # one decision every K=5 nominal steps; the step that ends the episode sends no record
    sent_nominal = record.steps - 1
    assert stats["decisions"]["EXECUTE"] == sent_nominal // 5
    assert np.all(np.abs(record.actions) <= 1.0)


def test_the_worker_sends_its_records_once_per_decision_interval(loop):
    env, source, refs = loop
    supervisor = start_supervisor(SupervisorSettings(port=0, rest_port=None, policy="threshold", references_dir=refs))
    link = SupervisorLink(f"127.0.0.1:{supervisor.port}")
    sent: list[tuple[str, int]] = []  # (message kind, records in it) after EpisodeStart
    opened = link.open

    def open_counting(*args, **kwargs):
        stream = opened(*args, **kwargs)
        send = stream._stream.send

        def counting(message):
            kind = message.WhichOneof("kind")
            sent.append((kind, len(message.steps.records) if kind == "steps" else int(kind == "step")))
            send(message)

        stream._stream.send = counting
        return stream

    link.open = open_counting
    spec = EpisodeSpec("libero_spatial", 0, 0, seed=3)
    try:
        record = run_episode(env, source, spec, DisturbanceConfig(enabled=True, window=(40 / 220, 40 / 220)), link)
        snapshot = supervisor.registry.snapshot(spec.episode_id)
    finally:
        link.close()
        supervisor.stop(0)
    nominal = record.steps - int(record.recovery.sum())
    assert record.recovery.sum() > 0  # the rollbacks' steps are among the batched records
    assert sent[-1] == ("end", 0) and all(kind in ("step", "steps") for kind, _ in sent[:-1])
    assert sum(n for _, n in sent) == record.steps == snapshot.steps  # every record arrived, once
    assert len(sent) - 1 <= nominal // link.decision_interval + 1  # one message per interval
    sent_nominal = nominal - (record.end_reason != "reset")  # the step that ends it sends no record
    assert snapshot.decisions_made == sent_nominal // link.decision_interval

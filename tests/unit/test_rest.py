"""The supervisor's REST app (services.supervisor.rest) through FastAPI's TestClient, over small
fakes of the session registry and the policy holder."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import pytest
from fastapi.testclient import TestClient

from services.supervisor.rest import create_app, public_settings
from services.supervisor.sessions import DecisionRecord, LatencyStats, RegistryStats, SessionCounts, SessionSnapshot

TOKEN = "s3cret-token"
EPISODE = "worker-0/libero_spatial/3/ep-7"


def _snapshot(episode_id: str, detailed: bool = False, **changes) -> SessionSnapshot:
    """A live session 42 control steps in (2 of them recovery), a RETRY at nominal step 10."""
    quality = [(k if k < 20 else k + 2, 1.0 - 0.01 * k, 1.0 - 0.005 * k) for k in range(40)]
    decisions = [
        DecisionRecord(1_700_000_001.0, 5, 4, "EXECUTE", 0.95, 0.97, 1),
        DecisionRecord(1_700_000_002.0, 10, 9, "RETRY", 0.9, 0.95, 1),
    ]
    fields = dict(
        episode_id=episode_id, task_id="libero_spatial/3", low_level_policy="scripted", explore=False, status="live",
        started_at=1_700_000_000.0, ended_at=None, steps=42, nominal_steps=40, q_local=0.8, q_global=0.6,
        decisions_made=2, last_mode="RETRY", recoveries={"RETRY": 1, "REPAIR": 0, "RESET": 0}, policy_version=1,
        quality=quality if detailed else None, decisions=decisions if detailed else None,
    )  # fmt: skip
    fields.update(changes)
    return SessionSnapshot(**fields)


def _stats(live: int = 1, p50: float | None = 1.5, p99: float | None = 4.25, **changes) -> RegistryStats:
    fields = dict(
        decisions={"EXECUTE": 7, "RETRY": 1},
        sessions=SessionCounts(live=live, total=live + 2, finished=1, cancelled=1, error=0),
        successes=1,
        failures=0,
        decision_latency_ms=LatencyStats(p50, p99, 8),
    )
    fields.update(changes)
    return RegistryStats(**fields)


class FakeRegistry:
    """SessionRegistry's read side over fixed snapshots (services.supervisor.sessions' own types)."""

    def __init__(self, *snapshots: SessionSnapshot, stats: RegistryStats | None = None):
        self.sessions = list(snapshots)
        self.stats_value = stats or _stats()

    def snapshots(self) -> list[SessionSnapshot]:
        return list(self.sessions)

    def snapshot(self, episode_id: str, detailed: bool = True) -> SessionSnapshot | None:
        for s in self.sessions:
            if s.episode_id == episode_id:
                return _snapshot(episode_id, detailed, **{"status": s.status}) if detailed else s
        return None

    def stats(self) -> RegistryStats:
        return self.stats_value


class CheckpointError(ValueError):
    pass


class FakePolicy:
    name = "learned"

    def __init__(self):
        self.version = 1
        self.loaded: list[str] = []

    def describe(self) -> dict[str, Any]:
        return {"kind": self.name, "hidden": [64, 64], "checkpoint": Path("/tmp/x.safetensors")}

    def load_checkpoint(self, path: str) -> int:
        if Path(path).read_bytes() != b"good":
            raise CheckpointError("not a safetensors file")
        self.loaded.append(path)
        self.version += 1
        return self.version


SETTINGS = {"rest_port": 0, "grpc_port": 0, "api_token": TOKEN, "nested": {"db_password": "x", "k": 5}}


def _client(registry=None, policy=None, api_token=TOKEN, ready=lambda: True, checkpoint_dir=None) -> TestClient:
    registry = registry if registry is not None else FakeRegistry(_snapshot(EPISODE))
    app = create_app(registry, policy or FakePolicy(), SETTINGS, api_token, ready, checkpoint_dir=checkpoint_dir)
    return TestClient(app, raise_server_exceptions=False)


def test_health_and_readiness():
    assert _client().get("/healthz").json() == {"status": "ok"}
    assert _client().get("/readyz").status_code == 200
    not_ready = _client(ready=lambda: False).get("/readyz")
    assert not_ready.status_code == 503 and not_ready.json() == {"status": "not ready"}


def test_readiness_probe_that_raises_is_not_ready():
    def broken() -> bool:
        raise RuntimeError("boom")

    assert _client(ready=broken).get("/readyz").status_code == 503


def test_policy_and_config_never_show_the_token():
    client = _client()
    policy = client.get("/v1/policy").json()
    assert policy["name"] == "learned" and policy["version"] == 1
    assert policy["description"]["checkpoint"] == "/tmp/x.safetensors"
    config = client.get("/v1/config").json()
    assert config == {"rest_port": 0, "grpc_port": 0, "nested": {"k": 5}}
    assert TOKEN not in client.get("/v1/config").text


def test_public_settings_strips_secrets_at_any_depth():
    cleaned = public_settings({"a": [{"API_TOKEN": "t", "b": 1}], "client_secret": "s", "c": (1, 2)})
    assert cleaned == {"a": [{"b": 1}], "c": [1, 2]}


def test_sessions_list_and_detail_with_slashes_in_the_id():
    fresh = _snapshot("a", steps=0, nominal_steps=0, q_local=1.0, q_global=1.0, last_mode=None, policy_version=None)
    ended = _snapshot("old/one", status="finished", ended_at=1_700_000_100.0, success=True, reason="success")
    client = _client(FakeRegistry(_snapshot(EPISODE), fresh, ended))
    sessions = client.get("/v1/sessions").json()["sessions"]
    assert [s["episode_id"] for s in sessions] == [EPISODE, "a"]  # live only, in the registry's order
    assert sessions[0]["last_mode"] == "RETRY" and sessions[0]["q_local"] == 0.8
    assert sessions[0]["recoveries"] == {"RETRY": 1, "REPAIR": 0, "RESET": 0}
    assert sessions[1]["last_mode"] is None and sessions[1]["policy_version"] is None
    everything = client.get("/v1/sessions", params={"include_finished": "true"}).json()["sessions"]
    assert [(s["episode_id"], s["status"]) for s in everything][-1] == ("old/one", "finished")

    detail = client.get(f"/v1/sessions/{EPISODE}").json()
    assert detail["episode_id"] == EPISODE and detail["task_id"] == "libero_spatial/3"
    assert len(detail["quality"]) == 40
    assert detail["quality"][2] == {"step": 2, "q_local": 0.98, "q_global": 0.99}
    assert detail["quality"][20]["step"] == 22  # after the two recovery steps
    assert [d["mode"] for d in detail["decisions"]] == ["EXECUTE", "RETRY"]
    assert detail["decisions"][1] == {
        "time": 1_700_000_002.0, "nominal_step": 10, "step": 9, "mode": "RETRY", "q_local": 0.9, "q_global": 0.95,
        "policy_version": 1, "target_fallback": False,
    }  # fmt: skip
    assert client.get("/v1/sessions/old/one").json()["status"] == "finished"


def test_unknown_session_is_404_with_a_message():
    r = _client().get("/v1/sessions/worker-9/nope")
    assert r.status_code == 404
    assert r.json() == {"detail": "no session with episode_id 'worker-9/nope'"}


def test_bad_query_is_422_with_a_message():
    r = _client().get("/v1/sessions", params={"include_finished": "perhaps"})
    assert r.status_code == 422 and r.json()["detail"].startswith("query.include_finished:")


def test_stats():
    stats = _client().get("/v1/stats").json()
    assert stats["decisions"] == {"EXECUTE": 7, "RETRY": 1, "REPAIR": 0, "RESET": 0}
    assert stats["sessions"] == {"live": 1, "total": 3, "finished": 1, "cancelled": 1, "error": 0}
    assert stats["successes"] == 1 and stats["failures"] == 0
    assert stats["decision_latency_ms"] == {"p50": 1.5, "p99": 4.25, "window": 8}


def test_stats_before_any_decision():
    registry = FakeRegistry(stats=_stats(decisions={}, p50=None, p99=None))
    stats = _client(registry).get("/v1/stats").json()
    assert stats["decision_latency_ms"]["p50"] is None and stats["decisions"]["RESET"] == 0


@pytest.fixture
def checkpoints(tmp_path: Path) -> dict[str, str]:
    (tmp_path / "good.ckpt").write_bytes(b"good")
    (tmp_path / "bad.ckpt").write_bytes(b"junk")
    (tmp_path / "outside.ckpt").write_bytes(b"good")
    (tmp_path / "ckpt").mkdir()
    for name in ("good.ckpt", "bad.ckpt"):
        (tmp_path / name).rename(tmp_path / "ckpt" / name)
    (tmp_path / "ckpt" / "link.ckpt").symlink_to(tmp_path / "outside.ckpt")
    root = tmp_path / "ckpt"
    return {
        "good": str(root / "good.ckpt"),
        "bad": str(root / "bad.ckpt"),
        "dir": str(root),
        "outside": str(tmp_path / "outside.ckpt"),
        "link": str(root / "link.ckpt"),
        "climb": str(root / ".." / "outside.ckpt"),
    }


def test_checkpoint_needs_the_bearer_token(checkpoints):
    policy = FakePolicy()
    client = _client(policy=policy, checkpoint_dir=Path(checkpoints["dir"]))
    body = {"path": checkpoints["good"]}
    for headers in ({}, {"Authorization": "Bearer wrong"}, {"Authorization": f"Basic {TOKEN}"}):
        r = client.post("/v1/policy/checkpoint", json=body, headers=headers)
        assert r.status_code == 401, headers
        assert "bearer token" in r.json()["detail"]
        assert r.headers["www-authenticate"] == "Bearer"
    assert policy.loaded == []

    r = client.post("/v1/policy/checkpoint", json=body, headers={"Authorization": f"Bearer {TOKEN}"})
    assert r.status_code == 200
    assert r.json() == {"name": "learned", "version": 2, "previous_version": 1, "path": checkpoints["good"]}
    assert client.get("/v1/policy").json()["version"] == 2


def test_checkpoint_without_a_configured_token_is_open(checkpoints):
    for token in (None, ""):
        client = _client(api_token=token, checkpoint_dir=Path(checkpoints["dir"]))
        r = client.post("/v1/policy/checkpoint", json={"path": checkpoints["good"]})
        assert r.status_code == 200 and r.json()["version"] == 2
    relative = client.post("/v1/policy/checkpoint", json={"path": "good.ckpt"})
    assert relative.status_code == 200 and relative.json()["path"] == checkpoints["good"]


def test_checkpoints_load_only_from_the_checkpoint_directory(checkpoints, caplog):
    policy = FakePolicy()
    client = _client(policy=policy, api_token=None, checkpoint_dir=Path(checkpoints["dir"]))
    for name in ("outside", "link", "climb"):
        r = client.post("/v1/policy/checkpoint", json={"path": checkpoints[name]})
        assert r.status_code == 403 and "outside the checkpoint directory" in r.json()["detail"], name
    assert policy.loaded == []
    assert "refused checkpoint" in caplog.text
    closed = _client(api_token=None).post("/v1/policy/checkpoint", json={"path": checkpoints["good"]})
    assert closed.status_code == 403 and "no checkpoint_dir" in closed.json()["detail"]


@pytest.mark.parametrize(
    ("body", "status", "message"),
    [
        ({"path": "/no/such/file.ckpt"}, 403, "'/no/such/file.ckpt' is outside the checkpoint directory"),
        ({"path": "none.ckpt"}, 404, "no checkpoint file 'none.ckpt' in the checkpoint directory"),
        ("dir", 404, "no checkpoint file"),
        ("bad", 422, "bad checkpoint"),
        ({}, 422, "body.path: Field required"),
        ({"path": ""}, 422, "body.path: String should have at least 1 character"),
        ({"path": 3}, 422, "body.path: Input should be a valid string"),
        ({"path": "x" * 5000}, 422, "body.path: String should have at most 4096 characters"),
        ({"path": "x" * 4000}, 404, "bad checkpoint path"),  # too long for the file system
        ({"path": "~no-such-user-here/p.ckpt"}, 404, "bad checkpoint path"),
        ({"path": "a\x00b"}, 404, "bad checkpoint path"),
    ],
)
def test_checkpoint_errors_say_what_was_wrong(checkpoints, body, status, message):
    if isinstance(body, str):
        body = {"path": checkpoints[body]}
    r = _client(api_token=None, checkpoint_dir=Path(checkpoints["dir"])).post("/v1/policy/checkpoint", json=body)
    assert r.status_code == status
    assert message in r.json()["detail"]


def test_malformed_json_is_422_not_a_traceback():
    r = _client(api_token=None).post(
        "/v1/policy/checkpoint", content=b"{not json", headers={"Content-Type": "application/json"}
    )
    assert r.status_code == 422
    assert "JSON" in r.json()["detail"] and "Traceback" not in r.text


def test_unknown_route_and_method_are_json():
    client = _client()
    assert client.get("/v2/nothing").json() == {"detail": "Not Found"}
    r = client.delete("/v1/sessions")
    assert r.status_code == 405 and r.json() == {"detail": "Method Not Allowed"}


def test_a_failing_registry_is_a_500_without_traceback():
    registry = FakeRegistry()

    def explode():  # a bug behind the API
        raise RuntimeError("registry lock poisoned at /secret/path")

    registry.snapshots = explode
    r = _client(registry).get("/v1/sessions")
    assert r.status_code == 500
    assert r.json() == {"detail": "internal error (RuntimeError)"}


def test_metrics():
    ended = _snapshot("old/one", status="finished")
    text = _client(FakeRegistry(_snapshot(EPISODE), ended)).get("/metrics").text
    assert "agentic_exec_supervisor_sessions_live 1.0" in text
    assert 'agentic_exec_supervisor_sessions_ended_total{status="cancelled"} 1.0' in text
    assert 'agentic_exec_supervisor_decisions_total{mode="EXECUTE"} 7.0' in text
    assert 'agentic_exec_supervisor_decisions_total{mode="RESET"} 0.0' in text
    assert f'agentic_exec_supervisor_q_local{{episode_id="{EPISODE}"}} 0.8' in text
    assert f'agentic_exec_supervisor_q_global{{episode_id="{EPISODE}"}} 0.6' in text
    assert "old/one" not in text  # quality series only for live sessions: bounded labels
    assert 'agentic_exec_supervisor_policy_version{policy="learned"} 1.0' in text
    assert 'agentic_exec_supervisor_decision_latency_ms{quantile="0.99"} 4.25' in text
    assert 'agentic_exec_supervisor_episodes_total{outcome="success"} 1.0' in text
    # Only this app's collectors: nothing from prometheus_client's global registry.
    assert "process_cpu_seconds_total" not in text and "python_gc" not in text


def test_metrics_of_two_apps_are_independent():
    one = _client(FakeRegistry(_snapshot("x"), stats=_stats(live=1)))
    two = _client(FakeRegistry(_snapshot("y"), _snapshot("z"), stats=_stats(live=2)))
    assert 'q_local{episode_id="x"}' in one.get("/metrics").text
    text = two.get("/metrics").text
    assert "sessions_live 2.0" in text and 'episode_id="x"' not in text


def test_openapi_describes_the_endpoints():
    spec = _client().get("/openapi.json").json()
    paths = spec["paths"]
    for path in ("/healthz", "/readyz", "/v1/policy", "/v1/config", "/v1/sessions", "/v1/stats", "/metrics"):
        assert path in paths, path
    assert "/v1/sessions/{episode_id}" in paths
    assert "/v1/policy/checkpoint" in paths and "401" in paths["/v1/policy/checkpoint"]["post"]["responses"]
    assert "SessionDetail" in spec["components"]["schemas"]
    assert "HTTPBearer" in spec["components"]["securitySchemes"]
    assert _client().get("/docs").status_code == 200


def test_live_page_is_self_contained():
    r = _client().get("/")
    assert r.status_code == 200 and r.headers["content-type"].startswith("text/html")
    html = r.text
    assert "no running episodes" in html and "<script>" in html
    assert (
        "<script src" not in html
        and "<link" not in html
        and "http://" not in html.replace("http://www.w3.org/2000/svg", "")
    )

"""The supervisor's REST API over a real SessionRegistry fed step records, served by a real
uvicorn on 127.0.0.1:0 and driven over HTTP with httpx; and its live page rendered by headless
Chromium (skipped when /usr/bin/chromium is absent: `scripts/system_deps.sh` installs it)."""

from __future__ import annotations

import shutil
import socket
import subprocess
import tempfile
from dataclasses import dataclass
from html.parser import HTMLParser
from pathlib import Path

import httpx
import numpy as np
import pytest

from agentic_exec.contract import ExecutionMode
from agentic_exec.method.network import NetworkConfig
from agentic_exec.method.policies import LearnedPolicy, PolicyHolder, ThresholdConfig, ThresholdPolicy
from agentic_exec.method.session import EpisodeInfo, SessionConfig, StepRecord, SupervisionSession
from services.supervisor.rest import RestServer, create_app, start_rest_server
from services.supervisor.server import SupervisorSettings
from services.supervisor.sessions import SessionRegistry

TOKEN = "integration-token"
EPISODE = "worker-1/libero_10/4/ep-12"
CHROMIUM = shutil.which("chromium") or "/usr/bin/chromium"
# 2 x 4 actor/critic on a 2-row history: a real checkpoint that loads in milliseconds.
SMALL_NET = NetworkConfig(obs_dim=2 * 25, actor_hidden=(4,), critic_hidden=(4,))


def _feed_episode(registry: SessionRegistry, episode_id: str, steps: int, stall_from: int) -> SupervisionSession:
    """Drive a real session as a worker would: the arm moves as commanded, then stalls (the
    action goes on, the pose stays) so q_local falls and the threshold rule recovers; after a
    RETRY or REPAIR four rollback steps follow (recovery records: no quality sample)."""
    session = registry.open(EpisodeInfo(episode_id, "libero_10/4", "scripted"))
    pos, rollback = np.zeros(3), 0
    for step in range(steps):
        action = np.array([0.5, 0, 0, 0, 0, 0, -1.0], np.float32)
        if rollback:
            rollback, action = rollback - 1, np.zeros(7, np.float32)
        elif step < stall_from:
            pos = pos + [0.025 * (1 + 0.1 * np.sin(step)), 0, 0]
        proprio = np.r_[pos, 0, 0, 0, 1, 0.04, 0.04, np.zeros(7)].astype(np.float32)
        decision = session.step(StepRecord(step, proprio, action, recovery=bool(action[6] == 0)))
        if decision is not None:
            registry.record_decision(decision.mode, decision.latency_ms)  # as the servicer does
            if decision.mode in (ExecutionMode.RETRY, ExecutionMode.REPAIR):
                rollback = 4
    return session


@dataclass
class Served:
    server: RestServer
    registry: SessionRegistry
    policy: PolicyHolder
    readiness: dict

    @property
    def url(self) -> str:
        return self.server.url


@pytest.fixture
def served(tmp_path):
    # Thresholds above the defaults: without a reference library q_global stays 1, and the rule
    # must still see a stalled arm as degraded.
    policy = PolicyHolder(ThresholdPolicy(ThresholdConfig(retry_below=0.8, repair_below=0.7)), obs_dim=50)
    registry, readiness = SessionRegistry(SessionConfig(), policy), {"ready": True}
    settings = {"rest_port": 0, "grpc_port": 0, "api_token": TOKEN, "decision_interval": 5}
    app = create_app(registry, policy, settings, TOKEN, lambda: readiness["ready"], checkpoint_dir=tmp_path)
    server = RestServer(app).start()
    try:
        yield Served(server, registry, policy, readiness)
    finally:
        server.stop()


def test_server_binds_port_zero_and_stops(served):
    assert served.server.port > 0
    assert httpx.get(f"{served.url}/healthz").json() == {"status": "ok"}
    # A second app in the same process: its own port and its own metrics registry.
    registry = SessionRegistry(SessionConfig(), served.policy)
    other = RestServer(create_app(registry, served.policy, {}, None, lambda: True)).start()
    try:
        assert other.port != served.server.port
        assert "sessions_live 0.0" in httpx.get(f"{other.url}/metrics").text
    finally:
        other.stop()
    with pytest.raises(OSError):
        socket.create_connection(("127.0.0.1", other.port), timeout=1).close()
    other.stop()  # idempotent


def test_started_from_supervisor_settings(served):
    settings = SupervisorSettings(port=0, rest_port=0, api_token="from-settings", policy="threshold")
    server = start_rest_server(settings, served.registry, served.policy, lambda: True)
    try:
        config = httpx.get(f"{server.url}/v1/config").json()
        assert config["rest_port"] == 0 and config["policy"] == "threshold" and "api_token" not in config
        url = f"{server.url}/v1/policy/checkpoint"
        denied = httpx.post(url, json={"path": "/nonexistent"}, headers={"Authorization": f"Bearer {TOKEN}"})
        assert denied.status_code == 401  # the settings' token, not the fixture's
        allowed = httpx.post(url, json={"path": "/nonexistent"}, headers={"Authorization": "Bearer from-settings"})
        assert allowed.status_code == 403  # authorised, but the settings name no checkpoint directory
    finally:
        server.stop()


def test_readiness_follows_the_probe(served):
    assert httpx.get(f"{served.url}/readyz").status_code == 200
    served.readiness["ready"] = False
    assert httpx.get(f"{served.url}/readyz").status_code == 503


def test_sessions_stats_and_metrics_over_http(served):
    _feed_episode(served.registry, EPISODE, steps=80, stall_from=30)
    ended = _feed_episode(served.registry, "worker-2/libero_10/4/ep-1", steps=12, stall_from=99)
    served.registry.close(ended, "finished", success=True, reason="success")
    with httpx.Client(base_url=served.url) as client:
        sessions = client.get("/v1/sessions").json()["sessions"]
        assert [s["episode_id"] for s in sessions] == [EPISODE]
        (live,) = sessions
        assert live["steps"] == 80 and live["status"] == "live" and live["recoveries"]["RETRY"] >= 1
        assert live["nominal_steps"] == 80 - 4 * (live["recoveries"]["RETRY"] + live["recoveries"]["REPAIR"])
        every = client.get("/v1/sessions?include_finished=true").json()["sessions"]
        assert [s["status"] for s in every] == ["live", "finished"]

        detail = client.get(f"/v1/sessions/{EPISODE}").json()
        assert len(detail["quality"]) == live["nominal_steps"]
        assert detail["quality"][-1]["q_local"] == pytest.approx(live["q_local"])
        assert {d["mode"] for d in detail["decisions"]} >= {"EXECUTE", "RETRY", "REPAIR"}
        assert client.get("/v1/sessions/worker-2/libero_10/4/ep-1").json()["success"] is True

        missing = client.get("/v1/sessions/worker-1/gone")
        assert missing.status_code == 404 and "worker-1/gone" in missing.json()["detail"]

        stats = client.get("/v1/stats").json()
        assert sum(stats["decisions"].values()) == len(detail["decisions"]) + 2
        assert stats["sessions"] == {"live": 1, "total": 2, "finished": 1, "cancelled": 0, "error": 0}
        assert stats["successes"] == 1 and stats["decision_latency_ms"]["p99"] > 0
        assert client.get("/v1/config").json() == {"rest_port": 0, "grpc_port": 0, "decision_interval": 5}
        assert client.get("/v1/policy").json()["name"] == "threshold"

        metrics = client.get("/metrics")
        assert metrics.headers["content-type"].startswith("text/plain")
        assert f'agentic_exec_supervisor_q_local{{episode_id="{EPISODE}"}}' in metrics.text
        assert 'ep-1"' not in metrics.text  # the finished episode has no quality series
        assert client.get("/openapi.json").json()["info"]["title"] == "agentic-exec supervisor"


def test_checkpoint_loading_with_a_real_policy_holder(served, tmp_path):
    good = LearnedPolicy.random(SMALL_NET, policy_version=7, history_length=2).save_checkpoint(
        tmp_path / "p.safetensors"
    )
    (tmp_path / "junk.safetensors").write_bytes(b"\x00" * 64)
    auth = {"Authorization": f"Bearer {TOKEN}"}
    with httpx.Client(base_url=served.url) as client:
        assert client.post("/v1/policy/checkpoint", json={"path": str(good)}).status_code == 401
        wrong = client.post("/v1/policy/checkpoint", json={"path": str(good)}, headers={"Authorization": "Bearer x"})
        assert wrong.status_code == 401

        bad = client.post("/v1/policy/checkpoint", json={"path": str(tmp_path / "junk.safetensors")}, headers=auth)
        assert bad.status_code == 422 and "not a safetensors file" in bad.json()["detail"]
        absent = client.post("/v1/policy/checkpoint", json={"path": str(tmp_path / "none")}, headers=auth)
        assert absent.status_code == 404 and "no checkpoint file" in absent.json()["detail"]
        assert client.get("/v1/policy").json()["name"] == "threshold"  # the current policy stayed

        ok = client.post("/v1/policy/checkpoint", json={"path": str(good)}, headers=auth)
        assert ok.status_code == 200, ok.text
        assert ok.json()["version"] == 7 and ok.json()["name"] == "learned"
        assert client.get("/v1/policy").json()["version"] == 7
        assert 'agentic_exec_supervisor_policy_version{policy="learned"} 7.0' in client.get("/metrics").text


# --- the live page in headless Chromium -----------------------------------------------------------------


class _Elements(HTMLParser):
    """Every element of a dumped DOM as (tag, attrs, text of the element and its descendants)."""

    def __init__(self):
        super().__init__()
        self.elements: list[tuple[str, dict, list[str]]] = []
        self._open: list[list[str]] = []

    def handle_starttag(self, tag, attrs):
        text: list[str] = []
        self.elements.append((tag, dict(attrs), text))
        if tag not in ("br", "meta", "img", "input", "link"):
            self._open.append(text)

    def handle_startendtag(self, tag, attrs):
        self.elements.append((tag, dict(attrs), []))

    def handle_endtag(self, tag):
        if self._open:
            self._open.pop()

    def handle_data(self, data):
        for text in self._open:
            text.append(data)

    def find(self, tag: str | None = None, cls: str | None = None, **attrs) -> list[tuple[dict, str]]:
        out = []
        for t, a, text in self.elements:
            if tag and t != tag:
                continue
            if cls and cls not in (a.get("class") or "").split():
                continue
            if all(a.get(k.replace("_", "-")) == v for k, v in attrs.items()):
                out.append((a, "".join(text).strip()))
        return out


def _chromium(url: str, *extra: str) -> str:
    if not Path(CHROMIUM).exists():
        pytest.skip(f"{CHROMIUM} is absent: run scripts/system_deps.sh (as root) to install chromium")
    with tempfile.TemporaryDirectory(prefix="chromium-profile-") as profile:
        result = subprocess.run(
            [CHROMIUM, "--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
             "--disable-background-networking", "--disable-component-update", "--disable-sync",
             f"--user-data-dir={profile}", "--virtual-time-budget=5000", *extra, url],
            capture_output=True, text=True, timeout=90,
        )  # fmt: skip
    assert result.returncode == 0, result.stderr[-2000:]
    return result.stdout


def test_live_page_plots_running_episodes(served, tmp_path):
    second = "worker-2/libero_10/4/ep-3"
    _feed_episode(served.registry, EPISODE, steps=80, stall_from=30)
    _feed_episode(served.registry, second, steps=20, stall_from=99)
    dom = _Elements()
    dom.feed(_chromium(served.url + "/", "--dump-dom"))
    details = {e: httpx.get(f"{served.url}/v1/sessions/{e}").json() for e in (EPISODE, second)}

    (empty,) = dom.find("p", id="empty")
    assert "hidden" in empty[0]
    assert sorted(a["data-episode-id"] for a, _ in dom.find("section", "episode")) == sorted(details)
    assert len(dom.find("svg", "plot")) == 2
    # Both series drawn, one vertex per quality sample.
    lines = dom.find("polyline", "q-local") + dom.find("polyline", "q-global")
    expected = sorted(2 * [len(d["quality"]) for d in details.values()])
    assert sorted(len(a["points"].split()) for a, _ in lines) == expected
    # One marker per decision, coloured by mode; a line and a grey band per rollback.
    modes = sorted(a["data-mode"] for a, _ in dom.find("circle", "decision"))
    assert modes == sorted(d["mode"] for detail in details.values() for d in detail["decisions"])
    recoveries = [d for d in details[EPISODE]["decisions"] if d["mode"] in ("RETRY", "REPAIR")]
    assert len(dom.find("line", "recovery")) == len(recoveries) > 0
    assert len(dom.find("rect", "rollback")) == len(recoveries)
    # Values from the registry reached the text.
    shown = [t for _, t in dom.find("span", "q-local-value")]
    assert f"q_local {details[EPISODE]['q_local']:.3f}" in shown
    assert [t for _, t in dom.find(id="policy")] == ["policy: threshold v0"]
    assert [t for _, t in dom.find("span", "stat", data_stat="live")] == ["live 2"]
    assert not [t for _, t in dom.find(id="status") if "unreachable" in t]

    shot = tmp_path / "live.png"
    _chromium(served.url + "/", f"--screenshot={shot}", "--window-size=1280,900", "--hide-scrollbars")
    assert shot.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and shot.stat().st_size > 10_000


def test_live_page_without_sessions(served):
    dom = _Elements()
    dom.feed(_chromium(served.url + "/", "--dump-dom"))
    (empty,) = dom.find("p", id="empty")
    assert "hidden" not in empty[0] and empty[1] == "no running episodes"
    assert dom.find("section", "episode") == []
    assert [t for _, t in dom.find(id="status") if t.startswith("updated")]

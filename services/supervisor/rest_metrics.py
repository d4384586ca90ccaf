"""Prometheus metrics of the supervisor, read from the session registry and the policy holder at
scrape time (a custom collector: nothing to keep in sync on the decision path).

Metric names (all prefixed `agentic_exec_supervisor_`):
- `sessions_live` gauge; `sessions_started_total` counter; `sessions_ended_total{status}`
  counter (finished, cancelled, error); `episodes_total{outcome="success"|"failure"}` counter.
- `decisions_total{mode}` counter, one series per ExecutionMode.
- `q_local{episode_id}`, `q_global{episode_id}` gauges: latest quality of each **live** session,
  so the label set is bounded by the live sessions (a finished episode's series disappears).
- `policy_version{policy}` gauge.
- `decision_latency_ms{quantile="0.5"|"0.99"}` gauge over the registry's latency window (NaN
  before the first decision; the registry keeps the percentiles, not a histogram).
- `grpc_unauthenticated_total{reason="missing"|"wrong"}` counter: gRPC calls refused for their
  bearer token (services.grpc_auth); absent when the gRPC server requires no token.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterator, Mapping
from typing import Any

from prometheus_client.core import CounterMetricFamily, GaugeMetricFamily, Metric
from prometheus_client.registry import Collector

from services.supervisor.rest_models import SessionSummary, Stats, as_dict

PREFIX = "agentic_exec_supervisor_"


def _value(x: float | None) -> float:
    return math.nan if x is None else float(x)


class SupervisorCollector(Collector):
    """Yields the metrics above from `registry.stats()`, `registry.snapshots()` and `policy`,
    read afresh at every scrape."""

    def __init__(self, registry: Any, policy: Any, grpc_refused: Callable[[], Mapping[str, int]] | None = None):
        self._registry = registry
        self._policy = policy
        self._grpc_refused = grpc_refused

    def collect(self) -> Iterator[Metric]:
        stats = Stats.model_validate(as_dict(self._registry.stats()))
        live = [SessionSummary.model_validate(as_dict(s)) for s in self._registry.snapshots()]
        live = [s for s in live if s.status == "live"]

        yield GaugeMetricFamily(PREFIX + "sessions_live", "Live supervised episodes", value=stats.sessions.live)
        yield CounterMetricFamily(PREFIX + "sessions_started", "Sessions ever opened", value=stats.sessions.total)
        ended = CounterMetricFamily(PREFIX + "sessions_ended", "Sessions ended, by how", labels=["status"])
        ended.add_metric(["finished"], stats.sessions.finished)
        ended.add_metric(["cancelled"], stats.sessions.cancelled)
        ended.add_metric(["error"], stats.sessions.error)
        yield ended

        outcomes = CounterMetricFamily(PREFIX + "episodes", "Finished episodes by outcome", labels=["outcome"])
        outcomes.add_metric(["success"], stats.successes)
        outcomes.add_metric(["failure"], stats.failures)
        yield outcomes

        decisions = CounterMetricFamily(PREFIX + "decisions", "Decisions of the agentic policy", labels=["mode"])
        for mode, n in stats.decisions.items():
            decisions.add_metric([mode], n)
        yield decisions

        q_local = GaugeMetricFamily(PREFIX + "q_local", "Latest local quality of a live session", labels=["episode_id"])
        q_global = GaugeMetricFamily(
            PREFIX + "q_global", "Latest global quality of a live session", labels=["episode_id"]
        )
        for s in live:
            q_local.add_metric([s.episode_id], s.q_local)
            q_global.add_metric([s.episode_id], s.q_global)
        yield q_local
        yield q_global

        version = GaugeMetricFamily(PREFIX + "policy_version", "Agentic policy version in use", labels=["policy"])
        version.add_metric([str(self._policy.name)], float(self._policy.version))
        yield version

        latency = GaugeMetricFamily(
            PREFIX + "decision_latency_ms", "Decision latency percentiles (ms)", labels=["quantile"]
        )
        latency.add_metric(["0.5"], _value(stats.decision_latency_ms.p50))
        latency.add_metric(["0.99"], _value(stats.decision_latency_ms.p99))
        yield latency

        refused = self._grpc_refused() if self._grpc_refused is not None else {}
        if refused:
            calls = CounterMetricFamily(
                PREFIX + "grpc_unauthenticated", "gRPC calls refused for their bearer token", labels=["reason"]
            )
            for reason, n in refused.items():
                calls.add_metric([reason], n)
            yield calls

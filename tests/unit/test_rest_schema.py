"""Schema conformance of the supervisor's REST API: schemathesis generates valid and invalid
requests from /openapi.json and checks every answer against the schema (status codes, content
types, bodies -- the error bodies included). Bounded: a fixed number of examples per operation,
derandomised, so the run takes well under a minute."""

from __future__ import annotations

import pytest
import schemathesis
from hypothesis import HealthCheck, settings

from agentic_exec.method.policies import PolicyHolder, ThresholdConfig, ThresholdPolicy
from agentic_exec.method.session import SessionConfig
from services.supervisor.rest import create_app
from services.supervisor.sessions import SessionRegistry

TOKEN = "fuzz-token"


def _app(checkpoint_dir):
    policy = PolicyHolder(ThresholdPolicy(ThresholdConfig()), obs_dim=SessionConfig().obs_dim)
    registry = SessionRegistry(SessionConfig(), policy)
    return create_app(registry, policy, {"rest_port": 0}, TOKEN, lambda: True, checkpoint_dir=checkpoint_dir)


def _schema():
    import tempfile

    schema = schemathesis.openapi.from_asgi("/openapi.json", _app(tempfile.mkdtemp(prefix="fuzz-ckpt-")))
    schema.config.generation.update(max_examples=25, deterministic=True)
    return schema


schema = _schema()


@pytest.mark.timeout(120)
@schema.parametrize()
@settings(max_examples=25, deadline=None, derandomize=True, suppress_health_check=list(HealthCheck))
def test_every_answer_matches_the_schema(case):
    case.call_and_validate(headers={"Authorization": f"Bearer {TOKEN}"})


def test_the_error_bodies_are_declared():
    """A 422 is declared as the body the API really sends (detail + errors), not FastAPI's default."""
    spec = _app(None).openapi()
    post = spec["paths"]["/v1/policy/checkpoint"]["post"]["responses"]
    assert post["422"]["content"]["application/json"]["schema"]["$ref"].endswith("/ValidationErrorBody")
    for code in ("401", "403", "404"):
        assert post[code]["content"]["application/json"]["schema"]["$ref"].endswith("/ErrorBody")
    assert "HTTPValidationError" not in spec["components"]["schemas"]

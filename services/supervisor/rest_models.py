"""Response and request models of the supervisor's REST API (they make /openapi.json useful).

They mirror the session registry's read types (services.supervisor.sessions: SessionSnapshot,
DecisionRecord, RegistryStats) field for field, so a snapshot's `to_dict()` validates straight
into them; modes are names ("EXECUTE", "RETRY", "REPAIR", "RESET"), times Unix seconds.
This module imports neither the registry nor torch: the REST layer stays light.
"""

from __future__ import annotations

from typing import Any

from pydantic import BaseModel, Field, field_validator

from agentic_exec.contract import ExecutionMode

MODE_NAMES = [m.name for m in ExecutionMode]
RECOVERY_MODE_NAMES = [m.name for m in ExecutionMode if m is not ExecutionMode.EXECUTE]


def as_dict(obj: Any) -> dict[str, Any]:
    """A registry value as a dict: its `to_dict()`, or the mapping itself."""
    return obj.to_dict() if hasattr(obj, "to_dict") else dict(obj)


class ErrorBody(BaseModel):
    """Every error answer (4xx, 500)."""

    detail: str = Field(description="What was wrong")


class Problem(BaseModel):
    loc: str = Field(description='Where, e.g. "body.path" or "query.include_finished"')
    msg: str = Field(description="What is wrong there")


class ValidationErrorBody(ErrorBody):
    """A 422: a request that does not validate (`errors` lists each problem), or a checkpoint
    file that is not one for this policy (no `errors`)."""

    errors: list[Problem] = Field(default_factory=list, description="Each problem of the request, when it is one")


class Health(BaseModel):
    status: str = Field(description='"ok" (liveness), "ready" or "not ready" (readiness)')


class PolicyInfo(BaseModel):
    name: str = Field(description='The agentic policy: "always-execute", "threshold" or "learned"')
    version: int = Field(description="Version published with every decision (a learned checkpoint's own)")
    description: dict[str, Any] = Field(description="What the policy holder says about it (PolicyHolder.describe())")


class CheckpointRequest(BaseModel):
    path: str = Field(
        min_length=1, max_length=4096, description="A learned-policy checkpoint file on the supervisor's host"
    )


class CheckpointResponse(BaseModel):
    name: str
    version: int = Field(description="The policy version now in use")
    previous_version: int
    path: str


class SessionSummary(BaseModel):
    episode_id: str
    task_id: str = Field(description='"<suite>/<task index>"')
    low_level_policy: str = Field(description="Backend name of the frozen low-level policy")
    explore: bool = Field(description="Modes sampled (training) rather than the most likely (evaluation)")
    status: str = Field(description='"live", or how it ended: "finished", "cancelled", "error"')
    started_at: float = Field(description="Unix time")
    ended_at: float | None = Field(description="Unix time; None while live")
    steps: int = Field(description="Control steps so far, nominal and recovery")
    nominal_steps: int
    q_local: float = Field(description="Latest local execution quality (1 before the first step)")
    q_global: float = Field(description="Latest global execution quality (1 without a reference library)")
    decisions_made: int
    last_mode: str | None = Field(description="The last decision's mode; None before the first decision")
    recoveries: dict[str, int] = Field(description="RETRY / REPAIR / RESET decisions so far")
    success: bool | None = Field(default=None, description="Outcome, once finished")
    reason: str = Field(default="", description='Why it ended: "success", "budget", "reset", "error"')
    policy_version: int | None = Field(default=None, description="Version of the policy that made the last decision")


class QualityPoint(BaseModel):
    step: int = Field(description="Control step of a nominal step (recovery steps have no sample)")
    q_local: float
    q_global: float


class Decision(BaseModel):
    time: float = Field(description="Unix time")
    nominal_step: int = Field(description="Nominal steps at the decision (a multiple of K)")
    step: int = Field(description="Control step of the record that triggered it")
    mode: str
    q_local: float
    q_global: float
    policy_version: int
    target_fallback: bool = Field(default=False, description="REPAIR found no contact-free state and fell back")


class SessionDetail(SessionSummary):
    quality: list[QualityPoint] = Field(description="Quality after each nominal step, oldest first")
    decisions: list[Decision] = Field(description="The episode's decisions, oldest first")

    @field_validator("quality", mode="before")
    @classmethod
    def _triples(cls, value: Any) -> Any:
        # The registry keeps (step, q_local, q_global) triples; the API names the fields.
        return [
            p if isinstance(p, dict | QualityPoint) else dict(zip(("step", "q_local", "q_global"), p, strict=True))
            for p in value or []
        ]


class SessionList(BaseModel):
    sessions: list[SessionSummary]


class SessionCounts(BaseModel):
    live: int
    total: int = Field(description="Sessions ever opened: live + finished + cancelled + error")
    finished: int = Field(description="Ended with EpisodeEnd")
    cancelled: int = Field(description="Stream ended without EpisodeEnd")
    error: int = Field(description="Ended by a malformed message")


class LatencyStats(BaseModel):
    p50: float | None = Field(description="ms from a decision step's record arriving to its Directive; None before any")
    p99: float | None
    window: int = Field(description="Decisions the percentiles are over (the most recent ones)")


class Stats(BaseModel):
    """Counts since the supervisor started (RegistryStats)."""

    decisions: dict[str, int] = Field(description="Decisions delivered per mode, all sessions")
    sessions: SessionCounts
    successes: int = Field(description="Finished sessions whose EpisodeEnd said success")
    failures: int
    decision_latency_ms: LatencyStats

    @field_validator("decisions", mode="after")
    @classmethod
    def _every_mode(cls, value: dict[str, int]) -> dict[str, int]:
        return {**dict.fromkeys(MODE_NAMES, 0), **value}

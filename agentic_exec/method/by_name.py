"""The agentic policies by the names the supervisor, `rollout --supervisor` and `eval
--supervisors` take them: a fixed rule, the oracle, or a learned checkpoint's path. Above both
`policies.py` and `oracle.py`, which builds on it."""

from __future__ import annotations

from pathlib import Path

from agentic_exec.contract import ALWAYS_EXECUTE, ORACLE, ORACLE_PUSH, POLICY_NAMES, THRESHOLD
from agentic_exec.method.oracle import OracleConfig, OraclePolicy
from agentic_exec.method.policies import (
    AgenticPolicy,
    AlwaysExecutePolicy,
    LearnedPolicy,
    ThresholdConfig,
    ThresholdPolicy,
)


def make_policy(spec: str, *, threshold: ThresholdConfig | None = None, **expect) -> AgenticPolicy:
    """ "always-execute", "threshold" (with `threshold`'s constants), "oracle" (a diagnostic on
    privileged facts) or the path of a learned checkpoint (checked against `expect`: obs_dim,
    decision_interval, history_length). Raises ValueError naming the known policies for anything
    else, CheckpointError for a bad file."""
    if spec == ALWAYS_EXECUTE:
        return AlwaysExecutePolicy()
    if spec == THRESHOLD:
        return ThresholdPolicy(threshold)
    if spec in (ORACLE, ORACLE_PUSH):
        return OraclePolicy(OracleConfig(after_push=spec == ORACLE_PUSH))
    if Path(spec).is_file():
        return LearnedPolicy.load_checkpoint(spec, **expect)
    raise ValueError(f"unknown policy {spec!r}: use one of {', '.join(POLICY_NAMES)} or a checkpoint file path")

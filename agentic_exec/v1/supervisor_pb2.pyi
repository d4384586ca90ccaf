from agentic_exec.v1 import tensor_pb2 as _tensor_pb2
from google.protobuf.internal import containers as _containers
from google.protobuf.internal import enum_type_wrapper as _enum_type_wrapper
from google.protobuf import descriptor as _descriptor
from google.protobuf import message as _message
from collections.abc import Iterable as _Iterable, Mapping as _Mapping
from typing import ClassVar as _ClassVar, Optional as _Optional, Union as _Union

DESCRIPTOR: _descriptor.FileDescriptor

class ExecutionMode(int, metaclass=_enum_type_wrapper.EnumTypeWrapper):
    __slots__ = ()
    EXECUTE: _ClassVar[ExecutionMode]
    RETRY: _ClassVar[ExecutionMode]
    REPAIR: _ClassVar[ExecutionMode]
    RESET: _ClassVar[ExecutionMode]
EXECUTE: ExecutionMode
RETRY: ExecutionMode
REPAIR: ExecutionMode
RESET: ExecutionMode

class WorkerMessage(_message.Message):
    __slots__ = ("start", "step", "end", "steps")
    START_FIELD_NUMBER: _ClassVar[int]
    STEP_FIELD_NUMBER: _ClassVar[int]
    END_FIELD_NUMBER: _ClassVar[int]
    STEPS_FIELD_NUMBER: _ClassVar[int]
    start: EpisodeStart
    step: StepRecord
    end: EpisodeEnd
    steps: StepRecords
    def __init__(self, start: _Optional[_Union[EpisodeStart, _Mapping]] = ..., step: _Optional[_Union[StepRecord, _Mapping]] = ..., end: _Optional[_Union[EpisodeEnd, _Mapping]] = ..., steps: _Optional[_Union[StepRecords, _Mapping]] = ...) -> None: ...

class StepRecords(_message.Message):
    __slots__ = ("records",)
    RECORDS_FIELD_NUMBER: _ClassVar[int]
    records: _containers.RepeatedCompositeFieldContainer[StepRecord]
    def __init__(self, records: _Optional[_Iterable[_Union[StepRecord, _Mapping]]] = ...) -> None: ...

class EpisodeStart(_message.Message):
    __slots__ = ("episode_id", "task_id", "low_level_policy", "explore", "seed", "worker_id", "sequence")
    EPISODE_ID_FIELD_NUMBER: _ClassVar[int]
    TASK_ID_FIELD_NUMBER: _ClassVar[int]
    LOW_LEVEL_POLICY_FIELD_NUMBER: _ClassVar[int]
    EXPLORE_FIELD_NUMBER: _ClassVar[int]
    SEED_FIELD_NUMBER: _ClassVar[int]
    WORKER_ID_FIELD_NUMBER: _ClassVar[int]
    SEQUENCE_FIELD_NUMBER: _ClassVar[int]
    episode_id: str
    task_id: str
    low_level_policy: str
    explore: bool
    seed: int
    worker_id: str
    sequence: int
    def __init__(self, episode_id: _Optional[str] = ..., task_id: _Optional[str] = ..., low_level_policy: _Optional[str] = ..., explore: _Optional[bool] = ..., seed: _Optional[int] = ..., worker_id: _Optional[str] = ..., sequence: _Optional[int] = ...) -> None: ...

class StepRecord(_message.Message):
    __slots__ = ("step", "proprio", "action", "contact", "recovery", "privileged", "oracle", "pushed")
    STEP_FIELD_NUMBER: _ClassVar[int]
    PROPRIO_FIELD_NUMBER: _ClassVar[int]
    ACTION_FIELD_NUMBER: _ClassVar[int]
    CONTACT_FIELD_NUMBER: _ClassVar[int]
    RECOVERY_FIELD_NUMBER: _ClassVar[int]
    PRIVILEGED_FIELD_NUMBER: _ClassVar[int]
    ORACLE_FIELD_NUMBER: _ClassVar[int]
    PUSHED_FIELD_NUMBER: _ClassVar[int]
    step: int
    proprio: _tensor_pb2.Tensor
    action: _tensor_pb2.Tensor
    contact: bool
    recovery: bool
    privileged: _tensor_pb2.Tensor
    oracle: OracleFacts
    pushed: bool
    def __init__(self, step: _Optional[int] = ..., proprio: _Optional[_Union[_tensor_pb2.Tensor, _Mapping]] = ..., action: _Optional[_Union[_tensor_pb2.Tensor, _Mapping]] = ..., contact: _Optional[bool] = ..., recovery: _Optional[bool] = ..., privileged: _Optional[_Union[_tensor_pb2.Tensor, _Mapping]] = ..., oracle: _Optional[_Union[OracleFacts, _Mapping]] = ..., pushed: _Optional[bool] = ...) -> None: ...

class OracleFacts(_message.Message):
    __slots__ = ("holding", "closed_empty", "misses", "drops", "fallen", "contact_steps", "still_steps", "progress", "subgoals", "misplaced", "obstacle_steps", "disturbed_steps", "disturbed")
    HOLDING_FIELD_NUMBER: _ClassVar[int]
    CLOSED_EMPTY_FIELD_NUMBER: _ClassVar[int]
    MISSES_FIELD_NUMBER: _ClassVar[int]
    DROPS_FIELD_NUMBER: _ClassVar[int]
    FALLEN_FIELD_NUMBER: _ClassVar[int]
    CONTACT_STEPS_FIELD_NUMBER: _ClassVar[int]
    STILL_STEPS_FIELD_NUMBER: _ClassVar[int]
    PROGRESS_FIELD_NUMBER: _ClassVar[int]
    SUBGOALS_FIELD_NUMBER: _ClassVar[int]
    MISPLACED_FIELD_NUMBER: _ClassVar[int]
    OBSTACLE_STEPS_FIELD_NUMBER: _ClassVar[int]
    DISTURBED_STEPS_FIELD_NUMBER: _ClassVar[int]
    DISTURBED_FIELD_NUMBER: _ClassVar[int]
    holding: bool
    closed_empty: bool
    misses: int
    drops: int
    fallen: bool
    contact_steps: int
    still_steps: int
    progress: int
    subgoals: int
    misplaced: int
    obstacle_steps: int
    disturbed_steps: int
    disturbed: bool
    def __init__(self, holding: _Optional[bool] = ..., closed_empty: _Optional[bool] = ..., misses: _Optional[int] = ..., drops: _Optional[int] = ..., fallen: _Optional[bool] = ..., contact_steps: _Optional[int] = ..., still_steps: _Optional[int] = ..., progress: _Optional[int] = ..., subgoals: _Optional[int] = ..., misplaced: _Optional[int] = ..., obstacle_steps: _Optional[int] = ..., disturbed_steps: _Optional[int] = ..., disturbed: _Optional[bool] = ...) -> None: ...

class EpisodeEnd(_message.Message):
    __slots__ = ("success", "reason")
    SUCCESS_FIELD_NUMBER: _ClassVar[int]
    REASON_FIELD_NUMBER: _ClassVar[int]
    success: bool
    reason: str
    def __init__(self, success: _Optional[bool] = ..., reason: _Optional[str] = ...) -> None: ...

class Directive(_message.Message):
    __slots__ = ("nominal_step", "step", "mode", "target_pos", "target_quat", "target_fallback", "q_local", "q_global", "policy_version", "generation", "actor_observation", "log_prob", "value", "target_gripper", "target_joints")
    NOMINAL_STEP_FIELD_NUMBER: _ClassVar[int]
    STEP_FIELD_NUMBER: _ClassVar[int]
    MODE_FIELD_NUMBER: _ClassVar[int]
    TARGET_POS_FIELD_NUMBER: _ClassVar[int]
    TARGET_QUAT_FIELD_NUMBER: _ClassVar[int]
    TARGET_FALLBACK_FIELD_NUMBER: _ClassVar[int]
    Q_LOCAL_FIELD_NUMBER: _ClassVar[int]
    Q_GLOBAL_FIELD_NUMBER: _ClassVar[int]
    POLICY_VERSION_FIELD_NUMBER: _ClassVar[int]
    GENERATION_FIELD_NUMBER: _ClassVar[int]
    ACTOR_OBSERVATION_FIELD_NUMBER: _ClassVar[int]
    LOG_PROB_FIELD_NUMBER: _ClassVar[int]
    VALUE_FIELD_NUMBER: _ClassVar[int]
    TARGET_GRIPPER_FIELD_NUMBER: _ClassVar[int]
    TARGET_JOINTS_FIELD_NUMBER: _ClassVar[int]
    nominal_step: int
    step: int
    mode: ExecutionMode
    target_pos: _tensor_pb2.Tensor
    target_quat: _tensor_pb2.Tensor
    target_fallback: bool
    q_local: float
    q_global: float
    policy_version: int
    generation: int
    actor_observation: _tensor_pb2.Tensor
    log_prob: float
    value: float
    target_gripper: float
    target_joints: _tensor_pb2.Tensor
    def __init__(self, nominal_step: _Optional[int] = ..., step: _Optional[int] = ..., mode: _Optional[_Union[ExecutionMode, str]] = ..., target_pos: _Optional[_Union[_tensor_pb2.Tensor, _Mapping]] = ..., target_quat: _Optional[_Union[_tensor_pb2.Tensor, _Mapping]] = ..., target_fallback: _Optional[bool] = ..., q_local: _Optional[float] = ..., q_global: _Optional[float] = ..., policy_version: _Optional[int] = ..., generation: _Optional[int] = ..., actor_observation: _Optional[_Union[_tensor_pb2.Tensor, _Mapping]] = ..., log_prob: _Optional[float] = ..., value: _Optional[float] = ..., target_gripper: _Optional[float] = ..., target_joints: _Optional[_Union[_tensor_pb2.Tensor, _Mapping]] = ...) -> None: ...

class GetConfigRequest(_message.Message):
    __slots__ = ()
    def __init__(self) -> None: ...

class SupervisorConfig(_message.Message):
    __slots__ = ("decision_interval", "history_length", "policy", "policy_version", "generation", "oracle_facts")
    DECISION_INTERVAL_FIELD_NUMBER: _ClassVar[int]
    HISTORY_LENGTH_FIELD_NUMBER: _ClassVar[int]
    POLICY_FIELD_NUMBER: _ClassVar[int]
    POLICY_VERSION_FIELD_NUMBER: _ClassVar[int]
    GENERATION_FIELD_NUMBER: _ClassVar[int]
    ORACLE_FACTS_FIELD_NUMBER: _ClassVar[int]
    decision_interval: int
    history_length: int
    policy: str
    policy_version: int
    generation: int
    oracle_facts: bool
    def __init__(self, decision_interval: _Optional[int] = ..., history_length: _Optional[int] = ..., policy: _Optional[str] = ..., policy_version: _Optional[int] = ..., generation: _Optional[int] = ..., oracle_facts: _Optional[bool] = ...) -> None: ...

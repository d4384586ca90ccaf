from agentic_exec.v1 import supervisor_pb2 as _supervisor_pb2
from agentic_exec.v1 import tensor_pb2 as _tensor_pb2
from google.protobuf.internal import containers as _containers
from google.protobuf import descriptor as _descriptor
from google.protobuf import message as _message
from collections.abc import Iterable as _Iterable, Mapping as _Mapping
from typing import ClassVar as _ClassVar, Optional as _Optional, Union as _Union

DESCRIPTOR: _descriptor.FileDescriptor

class TrainingDecision(_message.Message):
    __slots__ = ("nominal_step", "actor_observation", "privileged", "mode", "log_prob", "value", "policy_version", "generation")
    NOMINAL_STEP_FIELD_NUMBER: _ClassVar[int]
    ACTOR_OBSERVATION_FIELD_NUMBER: _ClassVar[int]
    PRIVILEGED_FIELD_NUMBER: _ClassVar[int]
    MODE_FIELD_NUMBER: _ClassVar[int]
    LOG_PROB_FIELD_NUMBER: _ClassVar[int]
    VALUE_FIELD_NUMBER: _ClassVar[int]
    POLICY_VERSION_FIELD_NUMBER: _ClassVar[int]
    GENERATION_FIELD_NUMBER: _ClassVar[int]
    nominal_step: int
    actor_observation: _tensor_pb2.Tensor
    privileged: _tensor_pb2.Tensor
    mode: _supervisor_pb2.ExecutionMode
    log_prob: float
    value: float
    policy_version: int
    generation: int
    def __init__(self, nominal_step: _Optional[int] = ..., actor_observation: _Optional[_Union[_tensor_pb2.Tensor, _Mapping]] = ..., privileged: _Optional[_Union[_tensor_pb2.Tensor, _Mapping]] = ..., mode: _Optional[_Union[_supervisor_pb2.ExecutionMode, str]] = ..., log_prob: _Optional[float] = ..., value: _Optional[float] = ..., policy_version: _Optional[int] = ..., generation: _Optional[int] = ...) -> None: ...

class TrainingEpisode(_message.Message):
    __slots__ = ("worker_id", "sequence", "episode_id", "task_id", "decisions", "success", "reason", "final_observation", "final_privileged", "steps", "recovery_steps")
    WORKER_ID_FIELD_NUMBER: _ClassVar[int]
    SEQUENCE_FIELD_NUMBER: _ClassVar[int]
    EPISODE_ID_FIELD_NUMBER: _ClassVar[int]
    TASK_ID_FIELD_NUMBER: _ClassVar[int]
    DECISIONS_FIELD_NUMBER: _ClassVar[int]
    SUCCESS_FIELD_NUMBER: _ClassVar[int]
    REASON_FIELD_NUMBER: _ClassVar[int]
    FINAL_OBSERVATION_FIELD_NUMBER: _ClassVar[int]
    FINAL_PRIVILEGED_FIELD_NUMBER: _ClassVar[int]
    STEPS_FIELD_NUMBER: _ClassVar[int]
    RECOVERY_STEPS_FIELD_NUMBER: _ClassVar[int]
    worker_id: str
    sequence: int
    episode_id: str
    task_id: str
    decisions: _containers.RepeatedCompositeFieldContainer[TrainingDecision]
    success: bool
    reason: str
    final_observation: _tensor_pb2.Tensor
    final_privileged: _tensor_pb2.Tensor
    steps: int
    recovery_steps: int
    def __init__(self, worker_id: _Optional[str] = ..., sequence: _Optional[int] = ..., episode_id: _Optional[str] = ..., task_id: _Optional[str] = ..., decisions: _Optional[_Iterable[_Union[TrainingDecision, _Mapping]]] = ..., success: _Optional[bool] = ..., reason: _Optional[str] = ..., final_observation: _Optional[_Union[_tensor_pb2.Tensor, _Mapping]] = ..., final_privileged: _Optional[_Union[_tensor_pb2.Tensor, _Mapping]] = ..., steps: _Optional[int] = ..., recovery_steps: _Optional[int] = ...) -> None: ...

class SubmitReply(_message.Message):
    __slots__ = ("accepted", "reason", "policy_version", "generation")
    ACCEPTED_FIELD_NUMBER: _ClassVar[int]
    REASON_FIELD_NUMBER: _ClassVar[int]
    POLICY_VERSION_FIELD_NUMBER: _ClassVar[int]
    GENERATION_FIELD_NUMBER: _ClassVar[int]
    accepted: bool
    reason: str
    policy_version: int
    generation: int
    def __init__(self, accepted: _Optional[bool] = ..., reason: _Optional[str] = ..., policy_version: _Optional[int] = ..., generation: _Optional[int] = ...) -> None: ...

class WatchPolicyRequest(_message.Message):
    __slots__ = ("have_generation", "have_version")
    HAVE_GENERATION_FIELD_NUMBER: _ClassVar[int]
    HAVE_VERSION_FIELD_NUMBER: _ClassVar[int]
    have_generation: int
    have_version: int
    def __init__(self, have_generation: _Optional[int] = ..., have_version: _Optional[int] = ...) -> None: ...

class PolicyUpdate(_message.Message):
    __slots__ = ("generation", "policy_version", "checkpoint")
    GENERATION_FIELD_NUMBER: _ClassVar[int]
    POLICY_VERSION_FIELD_NUMBER: _ClassVar[int]
    CHECKPOINT_FIELD_NUMBER: _ClassVar[int]
    generation: int
    policy_version: int
    checkpoint: bytes
    def __init__(self, generation: _Optional[int] = ..., policy_version: _Optional[int] = ..., checkpoint: _Optional[bytes] = ...) -> None: ...

class GetStatusRequest(_message.Message):
    __slots__ = ()
    def __init__(self) -> None: ...

class TrainerStatus(_message.Message):
    __slots__ = ("generation", "policy_version", "decisions", "episodes", "dropped", "pending_decisions")
    class DroppedEntry(_message.Message):
        __slots__ = ("key", "value")
        KEY_FIELD_NUMBER: _ClassVar[int]
        VALUE_FIELD_NUMBER: _ClassVar[int]
        key: str
        value: int
        def __init__(self, key: _Optional[str] = ..., value: _Optional[int] = ...) -> None: ...
    GENERATION_FIELD_NUMBER: _ClassVar[int]
    POLICY_VERSION_FIELD_NUMBER: _ClassVar[int]
    DECISIONS_FIELD_NUMBER: _ClassVar[int]
    EPISODES_FIELD_NUMBER: _ClassVar[int]
    DROPPED_FIELD_NUMBER: _ClassVar[int]
    PENDING_DECISIONS_FIELD_NUMBER: _ClassVar[int]
    generation: int
    policy_version: int
    decisions: int
    episodes: int
    dropped: _containers.ScalarMap[str, int]
    pending_decisions: int
    def __init__(self, generation: _Optional[int] = ..., policy_version: _Optional[int] = ..., decisions: _Optional[int] = ..., episodes: _Optional[int] = ..., dropped: _Optional[_Mapping[str, int]] = ..., pending_decisions: _Optional[int] = ...) -> None: ...

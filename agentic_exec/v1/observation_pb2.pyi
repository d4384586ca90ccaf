from agentic_exec.v1 import tensor_pb2 as _tensor_pb2
from google.protobuf.internal import containers as _containers
from google.protobuf import descriptor as _descriptor
from google.protobuf import message as _message
from collections.abc import Mapping as _Mapping
from typing import ClassVar as _ClassVar, Optional as _Optional, Union as _Union

DESCRIPTOR: _descriptor.FileDescriptor

class Observation(_message.Message):
    __slots__ = ("images", "state", "instruction", "task_id", "episode_id", "step", "privileged", "privileged_packed", "privileged_layout")
    class ImagesEntry(_message.Message):
        __slots__ = ("key", "value")
        KEY_FIELD_NUMBER: _ClassVar[int]
        VALUE_FIELD_NUMBER: _ClassVar[int]
        key: str
        value: _tensor_pb2.Tensor
        def __init__(self, key: _Optional[str] = ..., value: _Optional[_Union[_tensor_pb2.Tensor, _Mapping]] = ...) -> None: ...
    class PrivilegedEntry(_message.Message):
        __slots__ = ("key", "value")
        KEY_FIELD_NUMBER: _ClassVar[int]
        VALUE_FIELD_NUMBER: _ClassVar[int]
        key: str
        value: _tensor_pb2.Tensor
        def __init__(self, key: _Optional[str] = ..., value: _Optional[_Union[_tensor_pb2.Tensor, _Mapping]] = ...) -> None: ...
    IMAGES_FIELD_NUMBER: _ClassVar[int]
    STATE_FIELD_NUMBER: _ClassVar[int]
    INSTRUCTION_FIELD_NUMBER: _ClassVar[int]
    TASK_ID_FIELD_NUMBER: _ClassVar[int]
    EPISODE_ID_FIELD_NUMBER: _ClassVar[int]
    STEP_FIELD_NUMBER: _ClassVar[int]
    PRIVILEGED_FIELD_NUMBER: _ClassVar[int]
    PRIVILEGED_PACKED_FIELD_NUMBER: _ClassVar[int]
    PRIVILEGED_LAYOUT_FIELD_NUMBER: _ClassVar[int]
    images: _containers.MessageMap[str, _tensor_pb2.Tensor]
    state: _tensor_pb2.Tensor
    instruction: str
    task_id: str
    episode_id: str
    step: int
    privileged: _containers.MessageMap[str, _tensor_pb2.Tensor]
    privileged_packed: _tensor_pb2.Tensor
    privileged_layout: str
    def __init__(self, images: _Optional[_Mapping[str, _tensor_pb2.Tensor]] = ..., state: _Optional[_Union[_tensor_pb2.Tensor, _Mapping]] = ..., instruction: _Optional[str] = ..., task_id: _Optional[str] = ..., episode_id: _Optional[str] = ..., step: _Optional[int] = ..., privileged: _Optional[_Mapping[str, _tensor_pb2.Tensor]] = ..., privileged_packed: _Optional[_Union[_tensor_pb2.Tensor, _Mapping]] = ..., privileged_layout: _Optional[str] = ...) -> None: ...

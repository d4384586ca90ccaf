"""Tensor codec: numpy arrays <-> `agentic_exec.v1.Tensor` (raw bytes + dtype + shape)."""

from __future__ import annotations

import math

import numpy as np

from agentic_exec.v1 import tensor_pb2

_TO_NUMPY: dict[int, np.dtype] = {
    tensor_pb2.DTYPE_UINT8: np.dtype("<u1"),
    tensor_pb2.DTYPE_INT32: np.dtype("<i4"),
    tensor_pb2.DTYPE_INT64: np.dtype("<i8"),
    tensor_pb2.DTYPE_FLOAT16: np.dtype("<f2"),
    tensor_pb2.DTYPE_FLOAT32: np.dtype("<f4"),
    tensor_pb2.DTYPE_FLOAT64: np.dtype("<f8"),
    tensor_pb2.DTYPE_BOOL: np.dtype("?"),
}
_FROM_NUMPY: dict[np.dtype, int] = {dt.newbyteorder("="): code for code, dt in _TO_NUMPY.items()}

#: Largest tensor decode_tensor accepts, elements; guards against a shape that claims terabytes.
MAX_ELEMENTS = 1 << 30


class TensorError(ValueError):
    """A Tensor message is malformed or does not match what the receiver expects."""


def encode_tensor(array: np.ndarray) -> tensor_pb2.Tensor:
    """Encode an array as a Tensor; raises TensorError for dtypes the protocol lacks."""
    array = np.asarray(array)
    code = _FROM_NUMPY.get(array.dtype.newbyteorder("="))
    if code is None:
        known = ", ".join(sorted(str(d) for d in _FROM_NUMPY))
        raise TensorError(f"dtype {array.dtype} has no wire encoding; use one of {known}")
    data = np.ascontiguousarray(array, dtype=_TO_NUMPY[code]).tobytes()
    return tensor_pb2.Tensor(dtype=code, shape=list(array.shape), data=data)


def decode_tensor(
    message: tensor_pb2.Tensor,
    *,
    name: str = "tensor",
    dtype: np.dtype | str | None = None,
    shape: tuple[int | None, ...] | None = None,
) -> np.ndarray:
    """Decode a Tensor into a read-only array, validating it.

    `dtype` and `shape` state what the receiver expects; `None` in `shape` is a free
    dimension. Every mismatch raises TensorError with a message naming `name`.
    """
    if message.dtype not in _TO_NUMPY:
        kind = "unspecified" if message.dtype == tensor_pb2.DTYPE_UNSPECIFIED else f"unknown ({message.dtype})"
        raise TensorError(f"{name}: dtype is {kind}")
    wire = _TO_NUMPY[message.dtype]
    dims = tuple(int(d) for d in message.shape)
    if any(d < 0 for d in dims):
        raise TensorError(f"{name}: negative dimension in shape {list(dims)}")
    count = math.prod(dims)
    if count > MAX_ELEMENTS:
        raise TensorError(f"{name}: shape {list(dims)} has {count} elements, over the limit of {MAX_ELEMENTS}")
    data = message.data  # each read of a bytes field copies it: read once
    if len(data) != count * wire.itemsize:
        raise TensorError(
            f"{name}: {len(data)} bytes of data, but shape {list(dims)} of {wire.newbyteorder('=')} "
            f"needs {count * wire.itemsize}"
        )
    if dtype is not None and wire.newbyteorder("=") != np.dtype(dtype):
        raise TensorError(f"{name}: dtype {wire.newbyteorder('=')}, expected {np.dtype(dtype)}")
    if shape is not None and (
        len(shape) != len(dims) or any(e is not None and e != d for e, d in zip(shape, dims, strict=True))
    ):
        want = ["*" if e is None else e for e in shape]
        raise TensorError(f"{name}: shape {list(dims)}, expected {want}")
    array = np.frombuffer(data, dtype=wire).reshape(dims)
    if not wire.isnative:
        array = array.astype(wire.newbyteorder("="))
    return array

"""Tensor codec and Observation wire form: round trips and every rejection the server relies on."""

from __future__ import annotations

import numpy as np
import pytest

from agentic_exec.observation import STATE_DIM, Observation, observation_from_proto, observation_to_proto
from agentic_exec.tensor import MAX_ELEMENTS, TensorError, decode_tensor, encode_tensor
from agentic_exec.v1 import tensor_pb2

DTYPES = ["uint8", "int32", "int64", "float16", "float32", "float64", "bool"]
SHAPES = [(), (0,), (3, 0, 2), (5,), (2, 3, 4)]


def _sample(dtype: str, shape: tuple[int, ...]) -> np.ndarray:
    rng = np.random.default_rng(0)
    if dtype == "bool":
        return rng.random(shape) > 0.5
    return (rng.random(shape) * 100 - (0 if dtype == "uint8" else 50)).astype(dtype)


@pytest.mark.parametrize("shape", SHAPES, ids=str)
@pytest.mark.parametrize("dtype", DTYPES)
def test_round_trip_every_dtype_and_shape(dtype: str, shape: tuple[int, ...]) -> None:
    array = _sample(dtype, shape)
    message = tensor_pb2.Tensor.FromString(encode_tensor(array).SerializeToString())
    decoded = decode_tensor(message, dtype=dtype, shape=shape)
    assert decoded.dtype == np.dtype(dtype)
    assert decoded.shape == shape
    np.testing.assert_array_equal(decoded, array)
    assert not decoded.flags.writeable  # a view on the message bytes, documented as read-only


def test_round_trip_big_endian_and_non_contiguous_input() -> None:
    big = np.arange(6, dtype=">f4").reshape(2, 3)
    np.testing.assert_array_equal(decode_tensor(encode_tensor(big)), big)
    strided = np.arange(20, dtype=np.int32).reshape(4, 5)[:, ::2]
    np.testing.assert_array_equal(decode_tensor(encode_tensor(strided)), strided)


def test_encode_refuses_dtype_without_wire_form() -> None:
    with pytest.raises(TensorError, match="no wire encoding"):
        encode_tensor(np.zeros(3, dtype=np.complex64))


def test_free_dimension_in_expected_shape() -> None:
    decoded = decode_tensor(encode_tensor(np.zeros((4, 7), np.float32)), shape=(None, 7))
    assert decoded.shape == (4, 7)


@pytest.mark.parametrize(
    ("message", "kwargs", "match"),
    [
        (tensor_pb2.Tensor(shape=[2], data=b"\0\0"), {}, "dtype is unspecified"),
        (tensor_pb2.Tensor(dtype=99, shape=[1], data=b"\0"), {}, "dtype is unknown"),
        (tensor_pb2.Tensor(dtype=tensor_pb2.DTYPE_FLOAT32, shape=[3], data=b"\0" * 8), {}, "8 bytes of data"),
        (tensor_pb2.Tensor(dtype=tensor_pb2.DTYPE_UINT8, shape=[2, -1], data=b""), {}, "negative dimension"),
        (tensor_pb2.Tensor(dtype=tensor_pb2.DTYPE_UINT8, shape=[1 << 20, 1 << 20], data=b""), {}, "over the limit"),
        (tensor_pb2.Tensor(dtype=tensor_pb2.DTYPE_INT32, shape=[2], data=b"\0" * 8), {"dtype": "float32"}, "expected"),
        (tensor_pb2.Tensor(dtype=tensor_pb2.DTYPE_UINT8, shape=[2, 3], data=b"\0" * 6), {"shape": (3, 2)}, "expected"),
        (tensor_pb2.Tensor(dtype=tensor_pb2.DTYPE_UINT8, shape=[6], data=b"\0" * 6), {"shape": (2, 3)}, "expected"),
    ],
    ids=["unspecified", "unknown", "byte-count", "negative-dim", "huge-shape", "dtype-mismatch", "shape", "rank"],
)
def test_decode_rejects(message: tensor_pb2.Tensor, kwargs: dict, match: str) -> None:
    with pytest.raises(TensorError, match=match):
        decode_tensor(message, name="x", **kwargs)


def test_huge_shape_is_refused_before_allocating() -> None:
    # One element over the limit, with no data: refused by count, not by a failed allocation.
    message = tensor_pb2.Tensor(dtype=tensor_pb2.DTYPE_UINT8, shape=[MAX_ELEMENTS + 1], data=b"")
    with pytest.raises(TensorError, match="over the limit"):
        decode_tensor(message)


# --- Observation ---------------------------------------------------------------------------

CAMERAS = {"agentview": (8, 6), "wrist": (4, 4)}


def _obs(**changes) -> Observation:
    fields = dict(
        state=np.linspace(-1, 1, STATE_DIM, dtype=np.float32),
        instruction="pick up the bowl",
        task_id="libero_spatial/3",
        episode_id="ep-1",
        step=5,
        images={name: np.full((h, w, 3), 7, np.uint8) for name, (h, w) in CAMERAS.items()},
        privileged={"bowl_pos": np.array([0.1, 0.2, 0.3], np.float32)},
    )
    fields.update(changes)
    return Observation(**fields)


def test_observation_round_trip() -> None:
    obs = _obs()
    wire = observation_to_proto(obs)
    back = observation_from_proto(type(wire).FromString(wire.SerializeToString()), cameras=CAMERAS)
    np.testing.assert_array_equal(back.state, obs.state)
    assert (back.instruction, back.task_id, back.episode_id, back.step) == (
        "pick up the bowl",
        "libero_spatial/3",
        "ep-1",
        5,
    )
    assert set(back.images) == set(CAMERAS)
    np.testing.assert_array_equal(back.images["agentview"], obs.images["agentview"])
    np.testing.assert_array_equal(back.privileged["bowl_pos"], obs.privileged["bowl_pos"])
    np.testing.assert_array_equal(back.part("eef_pos"), obs.state[:3])


def test_observation_ignores_cameras_not_asked_for() -> None:
    back = observation_from_proto(observation_to_proto(_obs()), cameras={"wrist": (4, 4)})
    assert set(back.images) == {"wrist"}


def test_observation_missing_state() -> None:
    wire = observation_to_proto(_obs())
    wire.ClearField("state")
    with pytest.raises(TensorError, match="state is missing"):
        observation_from_proto(wire)


@pytest.mark.parametrize(
    ("changes", "match"),
    [
        ({"state": np.zeros(STATE_DIM - 1, np.float32)}, r"observation.state: shape \[15\], expected \[16\]"),
        ({"state": np.full(STATE_DIM, np.nan, np.float32)}, "non-finite"),
        ({"state": np.r_[np.zeros(STATE_DIM - 1), np.inf].astype(np.float32)}, "non-finite"),
        ({"episode_id": ""}, "episode_id is empty"),
        ({"step": -1}, "step is -1"),
        ({"images": {"agentview": np.zeros((8, 6, 3), np.uint8)}}, "lacks camera 'wrist'"),
        ({"images": {"agentview": np.zeros((6, 8, 3), np.uint8), "wrist": np.zeros((4, 4, 3), np.uint8)}}, "shape"),
        ({"images": {"agentview": np.zeros((8, 6, 3), np.float32), "wrist": np.zeros((4, 4, 3), np.uint8)}}, "dtype"),
        ({"images": {"agentview": np.zeros((8, 6), np.uint8), "wrist": np.zeros((4, 4, 3), np.uint8)}}, "shape"),
    ],
    ids=[
        "state-dim",
        "nan-state",
        "inf-state",
        "empty-episode",
        "negative-step",
        "missing-camera",
        "image-shape",
        "image-dtype",
        "image-rank",
    ],
)
def test_observation_rejects(changes: dict, match: str) -> None:
    with pytest.raises(TensorError, match=match):
        observation_from_proto(observation_to_proto(_obs(**changes)), cameras=CAMERAS)


def test_observation_state_dim_none_accepts_any_length() -> None:
    back = observation_from_proto(observation_to_proto(_obs(state=np.zeros(3, np.float32))), state_dim=None)
    assert back.state.shape == (3,)


def test_observation_rejects_malformed_privileged() -> None:
    """The map form (older senders) is still read and checked."""
    wire = observation_to_proto(_obs())
    wire.ClearField("privileged_packed")
    wire.privileged["bowl_pos"].CopyFrom(encode_tensor(np.zeros(3, np.float32)))
    wire.privileged["bowl_pos"].data = b"\0"
    with pytest.raises(TensorError, match=r"privileged\['bowl_pos'\]"):
        observation_from_proto(wire)


def test_privileged_state_travels_packed_in_one_tensor_and_reads_back_as_the_dict() -> None:
    privileged = {
        "bowl_1/pos": np.array([0.1, 0.2, 0.3], np.float32),
        "bowl_1/quat": np.array([0, 0, 0, 1], np.float32),
        "drawer/qpos": np.array([0.05], np.float32),
        "table/bbox": np.arange(6, dtype=np.float32).reshape(2, 3),
        "scalar": np.float32(7.0),
    }
    wire = observation_to_proto(_obs(privileged=privileged))
    assert len(wire.privileged) == 0 and tuple(wire.privileged_packed.shape) == (15,)
    assert wire.privileged_layout == "bowl_1/pos:3;bowl_1/quat:4;drawer/qpos:1;table/bbox:2x3;scalar:"
    back = observation_from_proto(wire).privileged
    assert list(back) == list(privileged)
    for key, value in privileged.items():
        np.testing.assert_array_equal(back[key], value)
        assert back[key].shape == np.shape(value)


def test_names_the_layout_cannot_carry_travel_in_the_map_form() -> None:
    wire = observation_to_proto(_obs(privileged={"a:b": np.ones(2, np.float32)}))
    assert not wire.HasField("privileged_packed") and list(wire.privileged) == ["a:b"]
    np.testing.assert_array_equal(observation_from_proto(wire).privileged["a:b"], np.ones(2, np.float32))


@pytest.mark.parametrize(
    ("layout", "match"),
    [("a:3;b", "not NAME:DIMS"), ("a:3;b:x", "not NAME:DIMS"), ("a:2", r"shape \[3\], expected \[2\]")],
)
def test_a_malformed_privileged_layout_is_refused(layout: str, match: str) -> None:
    wire = observation_to_proto(_obs(privileged={"a": np.zeros(3, np.float32)}))
    wire.privileged_layout = layout
    with pytest.raises(TensorError, match=match):
        observation_from_proto(wire)

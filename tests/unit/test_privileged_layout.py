"""The packed privileged state: layouts, the read-only mapping over one vector, and its wire form."""

from __future__ import annotations

import numpy as np
import pytest

from agentic_exec.observation import STATE_DIM, Observation, observation_from_proto, observation_to_proto
from agentic_exec.privileged import PackedPrivileged, PrivilegedLayout
from agentic_exec.tensor import TensorError

ENTRIES = (("bowl/pos", (3,)), ("table/bbox", (2, 3)), ("t", ()), ("none", (0,)))


def test_a_layout_places_each_entry_after_the_previous_one() -> None:
    layout = PrivilegedLayout(ENTRIES)
    assert layout.size == 10 and layout.names == ("bowl/pos", "table/bbox", "t", "none")
    assert layout.slots == {
        "bowl/pos": (0, 3, (3,)),
        "table/bbox": (3, 9, (2, 3)),
        "t": (9, 10, ()),
        "none": (10, 10, (0,)),
    }
    assert layout.text == "bowl/pos:3;table/bbox:2x3;t:;none:0"
    assert PrivilegedLayout.parse(layout.text) == layout
    assert PrivilegedLayout.parse("") == PrivilegedLayout(())


@pytest.mark.parametrize(
    ("entries", "match"),
    [((("a", (1,)), ("b", (2,)), ("a", (3,))), r"names \['a'\] more than once"), ((("a:b", (1,)),), "may not hold")],
)
def test_a_layout_refuses_names_it_cannot_carry(entries, match: str) -> None:
    with pytest.raises(TensorError, match=match):
        PrivilegedLayout(entries)


def test_the_mapping_reads_views_of_the_vector_in_layout_order() -> None:
    layout = PrivilegedLayout(ENTRIES)
    packed = PackedPrivileged(np.arange(10, dtype=np.float32), layout)
    assert list(packed) == list(layout.names) and len(packed) == 4 and "t" in packed and "x" not in packed
    np.testing.assert_array_equal(packed["table/bbox"], [[3, 4, 5], [6, 7, 8]])
    assert packed["t"].shape == () and float(packed["t"]) == 9.0 and packed["none"].shape == (0,)
    assert packed["bowl/pos"] is packed["bowl/pos"]  # made once
    assert np.shares_memory(packed["bowl/pos"], packed.flat)
    with pytest.raises(ValueError, match="read-only"):
        packed["bowl/pos"][0] = 1.0
    with pytest.raises(KeyError):
        packed["missing"]


def test_the_mapping_refuses_a_vector_of_another_size_or_dtype() -> None:
    layout = PrivilegedLayout(ENTRIES)
    with pytest.raises(TensorError, match=r"float32 \[9\], the layout needs float32 \[10\]"):
        PackedPrivileged(np.zeros(9, np.float32), layout)
    with pytest.raises(TensorError, match="float64"):
        PackedPrivileged(np.zeros(10), layout)


def test_packing_a_dict_keeps_its_order_values_and_shapes_as_float32() -> None:
    values = {"b": np.array([1.5, 2.5]), "a": np.float64(3.0), "m": np.ones((2, 2), np.int32)}
    packed = PackedPrivileged.of(values)
    assert list(packed) == ["b", "a", "m"] and packed.flat.dtype == np.float32
    for key, value in values.items():
        np.testing.assert_array_equal(packed[key], value)
        assert packed[key].shape == np.shape(value)
    assert PackedPrivileged.of(packed) is packed
    assert PackedPrivileged.of({"a;b": np.ones(1)}) is None


def test_a_packed_state_goes_on_the_wire_as_its_vector_and_comes_back_packed() -> None:
    packed = PackedPrivileged(np.arange(10, dtype=np.float32), PrivilegedLayout(ENTRIES))
    obs = Observation(state=np.zeros(STATE_DIM, np.float32), episode_id="e", privileged=packed)
    wire = observation_to_proto(obs)
    assert wire.privileged_packed.data == packed.flat.tobytes() and wire.privileged_layout == packed.layout.text
    back = observation_from_proto(type(wire).FromString(wire.SerializeToString())).privileged
    assert isinstance(back, PackedPrivileged) and back.layout == packed.layout
    np.testing.assert_array_equal(back.flat, packed.flat)


def test_a_wire_layout_that_names_an_entry_twice_is_refused() -> None:
    wire = observation_to_proto(
        Observation(state=np.zeros(STATE_DIM, np.float32), episode_id="e", privileged={"a": np.zeros(2)})
    )
    wire.privileged_layout = "a:1;a:1"
    with pytest.raises(TensorError, match="more than once"):
        observation_from_proto(wire)

"""Privileged state as one float32 vector: `PrivilegedLayout` says which named entry lies where,
`PackedPrivileged` reads the vector as the name -> array mapping policies use.

The simulation worker builds the vector directly (`sim_worker.privileged`) and it crosses the
wire as one tensor with its layout string (`observation.proto`, `privileged_packed` and
`privileged_layout`), so neither side touches the entries one by one: a receiver makes an
entry's array only when a policy reads it. A LIBERO scene has ~90 entries (~350 floats).
"""

from __future__ import annotations

import functools
from collections import Counter
from collections.abc import Iterator, Mapping

import numpy as np

from agentic_exec.tensor import TensorError


class PrivilegedLayout:
    """Names and shapes of the entries of a packed privileged vector, in order; immutable.

    `text` is the wire form: "name:DIMS" entries joined by ";", DIMS the dimensions joined by
    "x" (empty for a scalar), e.g. "bowl/pos:3;table/bbox:2x3;t:". Names are unique and hold
    neither ":" nor ";" (`fits` says whether a set of names can be carried)."""

    def __init__(self, entries: tuple[tuple[str, tuple[int, ...]], ...]) -> None:
        self.entries = tuple((name, tuple(int(d) for d in shape)) for name, shape in entries)
        self.names = tuple(name for name, _ in self.entries)
        twice = sorted(name for name, count in Counter(self.names).items() if count > 1)
        if twice:
            raise TensorError(f"privileged layout names {twice} more than once")
        if not self.fits(self.names):
            raise TensorError("privileged layout names may not hold ':' or ';'")
        self.slots: dict[str, tuple[int, int, tuple[int, ...]]] = {}
        offset = 0
        for name, shape in self.entries:
            size = int(np.prod(shape, dtype=np.int64))
            self.slots[name] = (offset, offset + size, shape)
            offset += size
        self.size = offset
        self.text = ";".join(f"{name}:{'x'.join(map(str, shape))}" for name, shape in self.entries)

    @staticmethod
    def fits(names) -> bool:
        """Whether these names can be carried by a layout string."""
        return not any(":" in name or ";" in name for name in names)

    @staticmethod
    @functools.lru_cache(maxsize=64)
    def parse(text: str) -> PrivilegedLayout:
        """The layout a wire string describes; TensorError when it is malformed. Cached: an
        episode sends the same string at every step."""
        entries = []
        for item in text.split(";") if text else []:
            name, sep, dims = item.rpartition(":")
            try:
                shape = tuple(int(d) for d in dims.split("x")) if dims else ()
            except ValueError:
                shape = None
            if not sep or not name or shape is None or any(d < 0 for d in shape):
                raise TensorError(f"observation.privileged_layout entry {item!r} is not NAME:DIMS")
            entries.append((name, shape))
        return PrivilegedLayout(tuple(entries))

    def pack(self, values: Mapping[str, np.ndarray]) -> PackedPrivileged:
        """`values` (this layout's names, same shapes) copied into one fresh vector."""
        flat = np.empty(self.size, dtype=np.float32)
        for name, (start, stop, _) in self.slots.items():
            flat[start:stop] = np.ravel(values[name])
        return PackedPrivileged(flat, self)

    def __eq__(self, other: object) -> bool:
        return isinstance(other, PrivilegedLayout) and other.entries == self.entries

    def __hash__(self) -> int:
        return hash(self.entries)

    def __repr__(self) -> str:
        return f"PrivilegedLayout({len(self.entries)} entries, {self.size} floats)"


class PackedPrivileged(Mapping):
    """A read-only name -> float32 array mapping over one packed vector (`flat`, `layout`).

    Each entry is a view into `flat`, made on first access; iteration follows the layout's
    order. `flat` is made read-only, so an entry cannot be changed behind the vector's back."""

    __slots__ = ("_views", "flat", "layout")

    def __init__(self, flat: np.ndarray, layout: PrivilegedLayout) -> None:
        if flat.dtype != np.float32 or flat.shape != (layout.size,):
            raise TensorError(
                f"packed privileged state: {flat.dtype} {list(flat.shape)}, the layout needs float32 [{layout.size}]"
            )
        flat.setflags(write=False)
        self.flat, self.layout = flat, layout
        self._views: dict[str, np.ndarray] = {}

    @classmethod
    def of(cls, values: Mapping[str, np.ndarray]) -> PackedPrivileged | None:
        """`values` packed (itself when already packed), or None when a name cannot travel in
        a layout string."""
        if isinstance(values, PackedPrivileged):
            return values
        if not PrivilegedLayout.fits(values):
            return None
        arrays = {name: np.asarray(value, dtype=np.float32) for name, value in values.items()}
        return _layout_of(tuple((name, array.shape) for name, array in arrays.items())).pack(arrays)

    def __getitem__(self, name: str) -> np.ndarray:
        view = self._views.get(name)
        if view is None:
            start, stop, shape = self.layout.slots[name]
            view = self._views[name] = self.flat[start:stop].reshape(shape)
        return view

    def __contains__(self, name: object) -> bool:
        return name in self.layout.slots

    def __iter__(self) -> Iterator[str]:
        return iter(self.layout.names)

    def __len__(self) -> int:
        return len(self.layout.names)

    def __repr__(self) -> str:
        return f"PackedPrivileged({len(self)} entries, {self.layout.size} floats)"


@functools.lru_cache(maxsize=64)
def _layout_of(entries: tuple[tuple[str, tuple[int, ...]], ...]) -> PrivilegedLayout:
    """One layout object per distinct set of entries: a sender of dicts sends the same entries
    at every step of an episode."""
    return PrivilegedLayout(entries)

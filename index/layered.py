"""Layered: a mapping that a snapshot copies in O(changes), not O(size).

Each CategoryIndex snapshot holds its own cad_id -> model table; a delta (one model added,
replaced or removed) makes a new snapshot. Copying a dict of 100,000 entries per delta costs
about 12 ms, and every replica applies every delta. A Layered is a base dict shared by the
snapshots that derive from it (never changed once shared) and a small overlay of this snapshot's
changes, copied with it; once the overlay outgrows about the square root of the size, the next
copy folds it into a fresh base, so a copy costs O(sqrt(n)) amortised.

It behaves as the dict it stands for, in the same order: a replaced key keeps its place, a new
one (or one removed and added again) comes last.
"""

from __future__ import annotations

import math
from collections.abc import Iterator
from typing import Generic, TypeVar

K = TypeVar("K")
V = TypeVar("V")

_GONE = object()  # a base key this snapshot removed


class Layered(Generic[K, V]):
    __slots__ = ("_base", "_over", "_len")

    def __init__(self, items: dict[K, V] | None = None):
        self._base: dict[K, V] = dict(items or {})
        # key -> (value or _GONE, after): `after` marks a base key that was removed and added
        # again, which dict order puts last; its value is then yielded with the overlay's keys.
        self._over: dict[K, tuple[object, bool]] = {}
        self._len = len(self._base)

    def copy(self) -> Layered[K, V]:
        new = object.__new__(Layered)
        if len(self._over) > max(32, math.isqrt(self._len)):
            new._base, new._over, new._len = dict(self.items()), {}, self._len
        else:
            new._base, new._over, new._len = self._base, dict(self._over), self._len
        return new

    def __len__(self) -> int:
        return self._len

    def __contains__(self, key: object) -> bool:
        held = self._over.get(key)  # type: ignore[arg-type]
        if held is not None:
            return held[0] is not _GONE
        return key in self._base

    def __getitem__(self, key: K) -> V:
        held = self._over.get(key)
        if held is not None:
            if held[0] is _GONE:
                raise KeyError(key)
            return held[0]  # type: ignore[return-value]
        return self._base[key]

    def get(self, key: K, default: V | None = None) -> V | None:
        try:
            return self[key]
        except KeyError:
            return default

    def __setitem__(self, key: K, value: V) -> None:
        if key in self:  # replaced: in its place
            held = self._over.get(key)
            self._over[key] = (value, held[1] if held is not None else False)
            return
        self._over.pop(key, None)  # added: last, as a dict would put it
        self._over[key] = (value, key in self._base)
        self._len += 1

    def __delitem__(self, key: K) -> None:
        if key not in self:
            raise KeyError(key)
        if key in self._base:
            self._over[key] = (_GONE, False)
        else:
            del self._over[key]
        self._len -= 1

    def pop(self, key: K) -> V:
        value = self[key]
        del self[key]
        return value

    def items(self) -> Iterator[tuple[K, V]]:
        over = self._over
        for key, value in self._base.items():
            held = over.get(key)
            if held is None:
                yield key, value
            elif held[0] is not _GONE and not held[1]:
                yield key, held[0]  # type: ignore[misc]
        for key, (held_value, after) in over.items():
            if held_value is not _GONE and (after or key not in self._base):
                yield key, held_value  # type: ignore[misc]

    def __iter__(self) -> Iterator[K]:
        return (key for key, _ in self.items())

    def values(self) -> Iterator[V]:
        return (value for _, value in self.items())

"""The process-wide cache of CAD models' heavy arrays (points and local features).

An index keeps every model's record and global descriptor in memory; a model's xyz (N, 3) and
local (N, C) are fetched from its store when first read (`StoredArrays`: a folder's .npy files
read by offsets, or one PostgreSQL row) and kept in `ARRAYS`, one LRU bounded in bytes
(`CORSAIR_CATALOG__CACHE_MB`, applied by the service with `ARRAYS.resize`).

Keys name the bytes' origin exactly: (store, category, cad_id, version), where the store is a
category folder (written once, never changed in place) or a database URL. A version is never
reused, so a replaced model has a new key and is never served from the old entry.

A reader holds what it got: an entry evicted while a request uses its arrays stays alive for
that request (plain references), and the next read fetches the same bytes again.
"""

import os
import threading
import weakref
from collections import OrderedDict
from collections.abc import Callable, Hashable
from pathlib import Path
from typing import Protocol

import numpy as np

DEFAULT_CACHE_MB = 1024

Arrays = tuple[np.ndarray, np.ndarray]  # xyz (N, 3) float32, local (N, C) float32


class ByteLRU:
    """A least-recently-used map bounded by the bytes its values are charged: after every call
    the charged total is at most `budget` (a value larger than the budget is not kept)."""

    def __init__(self, budget: int):
        self._entries: OrderedDict[Hashable, tuple[object, int]] = OrderedDict()
        self._lock = threading.Lock()
        self.budget = max(0, int(budget))
        self.nbytes = 0
        self.hits = self.misses = self.evictions = 0

    def get(self, key: Hashable):
        """The value of `key` (now the most recent), or None."""
        with self._lock:
            entry = self._entries.get(key)
            if entry is None:
                self.misses += 1
                return None
            self._entries.move_to_end(key)
            self.hits += 1
            return entry[0]

    def put(self, key: Hashable, value, nbytes: int):
        """Keep `value` under `key`, charged `nbytes`, unless another thread put one first:
        returns the value kept (that one), so concurrent readers share one object."""
        with self._lock:
            entry = self._entries.get(key)
            if entry is not None:
                self._entries.move_to_end(key)
                return entry[0]
            if nbytes <= self.budget:
                self._entries[key] = (value, nbytes)
                self.nbytes += nbytes
                self._evict()
            return value

    def charge(self, key: Hashable, nbytes: int) -> None:
        """Charge `key`'s value `nbytes` now (it grew); evicts to stay within the budget."""
        with self._lock:
            entry = self._entries.get(key)
            if entry is None:
                return
            self.nbytes += nbytes - entry[1]
            self._entries[key] = (entry[0], nbytes)
            self._evict()

    def discard(self, key: Hashable) -> None:
        with self._lock:
            entry = self._entries.pop(key, None)
            if entry is not None:
                self.nbytes -= entry[1]

    def resize(self, budget: int) -> None:
        with self._lock:
            self.budget = max(0, int(budget))
            self._evict()

    def clear(self) -> None:
        with self._lock:
            self._entries.clear()
            self.nbytes = 0

    def __len__(self) -> int:
        with self._lock:
            return len(self._entries)

    def __contains__(self, key: Hashable) -> bool:
        with self._lock:
            return key in self._entries

    def _evict(self) -> None:
        while self.nbytes > self.budget and self._entries:
            _, (_, nbytes) = self._entries.popitem(last=False)
            self.nbytes -= nbytes
            self.evictions += 1


# Every model's arrays in this process, whatever index or store they come from.
ARRAYS = ByteLRU(DEFAULT_CACHE_MB * 2**20)


class ArraySource(Protocol):
    """Where one category's arrays live (a category folder, a database)."""

    origin: str  # names the bytes: a category folder's path, or a database URL and category

    def fetch(self, ref: "StoredArrays") -> Arrays:
        """The arrays of `ref`'s model at its version; StaleModel if the store holds another."""
        ...


def prefetch(models) -> None:
    """Fetch the arrays of `models` (CadModels) that are not in ARRAYS, in one call per store
    that can read many at once (`fetch_many`: one PostgreSQL query for the re-ranking's 20
    shortlisted models instead of 20); models held in memory, or whose store reads one at a
    time, are left to their first read."""
    missing: dict[int, tuple[object, dict[tuple, StoredArrays]]] = {}
    for m in models:
        ref = getattr(m, "stored", None)
        if ref is not None and ref.key not in ARRAYS:
            missing.setdefault(id(ref.source), (ref.source, {}))[1][ref.key] = ref
    for source, unique in missing.values():
        refs = list(unique.values())
        many = getattr(source, "fetch_many", None)
        if many is None or len(refs) < 2:
            continue
        for ref, (xyz, local) in zip(refs, many(refs), strict=True):
            ARRAYS.put(ref.key, (xyz, local), xyz.nbytes + local.nbytes)


class StaleModel(LookupError):
    """The store no longer holds that version of the model (replaced since this index was
    read, and its arrays were not in the cache): a newer index serves the new version."""


class StoredArrays:
    """A model's arrays in its store, fetched through ARRAYS on each read (not kept here)."""

    __slots__ = ("source", "cad_id", "version", "n_points", "local_dim", "row")

    def __init__(self, source: ArraySource, cad_id: str, version: int, n_points: int,
                 local_dim: int, row: int = 0):  # fmt: skip
        self.source, self.cad_id, self.version = source, cad_id, version
        self.n_points, self.local_dim = n_points, local_dim
        self.row = row  # a folder's first row of the model in points.npy and local.npy

    @property
    def key(self) -> tuple[str, str, int]:
        return self.source.origin, self.cad_id, self.version

    def arrays(self) -> Arrays:
        xyz, local = cached(self.key, lambda: self.source.fetch(self))
        if xyz.shape != (self.n_points, 3) or local.shape != (self.n_points, self.local_dim):
            raise ValueError(f"model {self.cad_id!r}: stored arrays of unexpected shapes")
        return xyz, local

    def seed(self, arrays: Arrays) -> None:
        """Put arrays already in hand (a write's) in the cache under this model's key."""
        xyz, local = arrays
        ARRAYS.put(self.key, (xyz, local), xyz.nbytes + local.nbytes)


def cached(key: Hashable, fetch: Callable[[], Arrays]) -> Arrays:
    """ARRAYS' entry of `key`, fetched (and kept) on a miss."""
    found = ARRAYS.get(key)
    if found is not None:
        return found  # type: ignore[return-value]
    xyz, local = fetch()
    return ARRAYS.put(key, (xyz, local), xyz.nbytes + local.nbytes)  # type: ignore[return-value]


class FolderArrays:
    """One category folder's points.npy and local.npy, read by rows (os.preadv) from files
    opened once, here: a folder that a later write removes stays readable for the indexes
    that read it, and its files close when the last of them is dropped."""

    def __init__(self, folder: Path):
        self.origin = str(Path(folder).resolve())
        self._points = _NpyRows(Path(folder) / "points.npy")
        self._local = _NpyRows(Path(folder) / "local.npy")
        self.local_dim = self._local.width

    def fetch(self, ref: StoredArrays) -> Arrays:
        start, stop = ref.row, ref.row + ref.n_points
        return self._points.rows(start, stop), self._local.rows(start, stop)


class _NpyRows:
    """Rows of a 2-D C-order .npy file, read without mapping or loading the file."""

    def __init__(self, path: Path):
        fd = os.open(path, os.O_RDONLY)
        self._close = weakref.finalize(self, os.close, fd)
        self._fd = fd
        with open(fd, "rb", closefd=False) as f:
            major, _ = np.lib.format.read_magic(f)
            read = np.lib.format.read_array_header_1_0 if major == 1 else (
                np.lib.format.read_array_header_2_0
            )  # fmt: skip
            shape, fortran, dtype = read(f)
            self._offset = f.tell()
        if fortran or len(shape) != 2:
            raise ValueError(f"{path}: expected a 2-D C-order array, got shape {shape}")
        self.rows_total, self.width, self.dtype = shape[0], shape[1], dtype
        self._row_bytes = shape[1] * dtype.itemsize

    def rows(self, start: int, stop: int) -> np.ndarray:
        if not 0 <= start <= stop <= self.rows_total:
            raise ValueError(f"rows {start}:{stop} are outside 0:{self.rows_total}")
        out = np.empty((stop - start, self.width), self.dtype)
        if out.nbytes:
            at = self._offset + start * self._row_bytes
            got = os.preadv(self._fd, [memoryview(out).cast("B")], at)  # type: ignore[arg-type]
            if got != out.nbytes:
                raise OSError(f"short read: {got} of {out.nbytes} bytes")
        return out

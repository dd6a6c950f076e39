"""The on-disk CAD catalog: per category, every model's points, local features and global
descriptor, with the descriptors in a FAISS index for retrieval.

Layout of an index folder (several categories live side by side)::

    manifest.json             {"format": 1, "categories": {"chair": {"dir": "chair.<token>", ...}}}
    chair.<token>/meta.json   category, symmetry classes, extractor, one record per model
    chair.<token>/points.npy  (sum N_i, 3) float32, model i at rows offsets[i]:offsets[i+1]
    chair.<token>/local.npy   (sum N_i, C) float32, the local features of those rows
    chair.<token>/global.faiss  IndexFlatL2 over the (n_models, D) global descriptors

Writes are atomic: a category is written to a fresh folder, then manifest.json is replaced with
os.replace, and only then is the old folder removed. A reader sees the old or the new category,
never a mix, and a crash mid-write leaves the old index intact; the folders are fsynced after
each rename (index/durable.py), so a write that returned survives a power loss. `upsert_models`
and `delete_model` read, change and rewrite one category under the writers' lock, so writers in
several processes never lose each other's changes.

Versions: the manifest counts its writes (`seq`); every model a write stores gets that write's
seq as its `version`, kept in its category's meta.json. A version therefore grows with every
write of a cad_id and is never reused, even after a delete and re-create (as in the PostgreSQL
store). A record or manifest written before versions existed reads as version 1 (seq 1).
"""

import dataclasses
import fcntl
import json
import secrets
import shutil
import threading
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import faiss
import numpy as np

from index import model_cache, search_index
from index.durable import fsync_dir, fsync_files
from index.durable import write_json_atomic as _write_json_atomic
from index.layered import Layered
from index.model_cache import FolderArrays, StoredArrays

FORMAT = 1
_READ_BATCH = 256  # models whose arrays a write reads from a lazy source at once
MANIFEST = "manifest.json"
# What must agree for two sets of features to be comparable (FeatureExtractor.describe() keys).
EXTRACTOR_IDENTITY = ("name", "version", "voxel_size")
# A write's precondition on the model it replaces or deletes (HTTP If-Match): "*" = it must
# exist; a set = its current version must be one of these; None = no condition.
IfMatch = Literal["*"] | frozenset[int] | None


class CatalogUnavailable(Exception):
    """The store cannot be reached now (a database that is down, restarting or out of
    connections): the same request may succeed later. A write interrupted by it may or may not
    have been committed; a retry with the same idempotency key settles which."""


class VersionMismatch(Exception):
    """The model's current version (None: absent) does not satisfy the write's if_match."""

    def __init__(self, category: str, cad_id: str, current: int | None):
        self.category, self.cad_id, self.current = category, cad_id, current
        now = "does not exist" if current is None else f"is at version {current}"
        super().__init__(f"model {cad_id!r} of category {category!r} {now}")


class _Heavy:
    """A model's heavy array (xyz or local): the one it was built with, or, for a model read
    from a store (`stored`), fetched through the process-wide cache on each read
    (index/model_cache.py) and never kept on the model, so an index holds no points."""

    def __init__(self, which: int):
        self.which = which

    def __set_name__(self, owner, name: str) -> None:
        self.slot = "_" + name

    def __get__(self, model, owner=None):
        if model is None:
            raise AttributeError(self.slot[1:])  # no class-level default for the dataclass
        held = model.__dict__[self.slot]
        return held if held is not None else model.stored.arrays()[self.which]

    def __set__(self, model, value) -> None:
        model.__dict__[self.slot] = value


@dataclass(frozen=True)
class CadModel:
    """One CAD model as stored: xyz (N, 3) float32, local (N, C) float32, global_ (D,) float32.

    Built from arrays (a write, a test), it holds them. Read from a store, its xyz and local are
    None here and `stored` fetches them when read, through the cache (index/model_cache.py): a
    reader that needs both at once, or across a request, takes `arrays()` and holds those."""

    cad_id: str
    category: str
    source: str
    xyz: np.ndarray = _Heavy(0)  # type: ignore[assignment]
    local: np.ndarray = _Heavy(1)  # type: ignore[assignment]
    global_: np.ndarray  # type: ignore[misc]
    symmetry_classes: int | None = None  # this model's own G; None: its category's
    version: int = 1  # the seq of the write that stored it (set by the store's writes)
    stored: StoredArrays | None = field(default=None, repr=False, compare=False)

    @classmethod
    def in_store(
        cls, cad_id: str, category: str, source: str, global_: np.ndarray,
        symmetry_classes: int | None, version: int, stored: StoredArrays,
    ) -> "CadModel":  # fmt: skip
        """A model whose points and local features stay in its store (`stored`)."""
        none: Any = None
        return cls(cad_id, category, source, none, none, global_, symmetry_classes, version, stored)

    def arrays(self) -> tuple[np.ndarray, np.ndarray]:
        """(xyz, local), read together (one cache entry)."""
        held = self.__dict__["_xyz"], self.__dict__["_local"]
        if held[0] is not None or self.stored is None:
            return held
        return self.stored.arrays()

    @property
    def n_points(self) -> int:
        """N, without fetching the arrays."""
        return self.stored.n_points if self.stored is not None else len(self.__dict__["_xyz"])

    @property
    def local_dim(self) -> int:
        """C, without fetching the arrays."""
        if self.stored is not None:
            return self.stored.local_dim
        return self.__dict__["_local"].shape[1]

    def with_version(self, version: int) -> "CadModel":
        """This model at another version: its arrays read once, in hand (a write's input)."""
        xyz, local = self.arrays()
        return dataclasses.replace(self, xyz=xyz, local=local, version=version, stored=None)


@dataclass(frozen=True)
class CategoryData:
    """Everything needed to write (or that was read for) one category."""

    category: str
    symmetry_classes: int
    extractor: dict  # FeatureExtractor.describe() of the extractor that built it
    models: tuple[CadModel, ...]
    # Caller units per canonical unit: models are stored as (caller xyz) / scale, at the object
    # size the features were designed for; the service scales queries and poses the same way.
    scale: float = 1.0


class _Rows:
    """The global descriptors of one category's snapshots, in one FAISS index that only grows:
    row r (FAISS label r) is `cad_ids[r]`. A delta appends a row; a snapshot (CategoryIndex)
    searches only the rows it holds (its `live` bitmap), so rows appended after it and rows it
    dropped are invisible to it. Shared by the snapshots built from one another by deltas;
    `lock` keeps an append from reallocating the index under a search. The index is flat (exact)
    or approximate (HNSW, IVF) as `config` says for its size (index/search_index.py); `built`:
    the rows it was built (an IVF index: trained) with."""

    def __init__(
        self, faiss_index: faiss.Index, cad_ids: list[str],
        config: search_index.SearchConfig | None = None,
    ):  # fmt: skip
        self.faiss = faiss_index
        self.cad_ids = cad_ids  # append-only, like the index
        self.lock = threading.Lock()
        self.config = config or search_index.current()
        self.kind = search_index.kind_of(faiss_index)
        self.built = faiss_index.ntotal

    @classmethod
    def of(cls, models) -> "_Rows":
        """Flat rows of `models`: the stored form (global.faiss)."""
        flat = faiss.IndexFlatL2(len(models[0].global_))
        flat.add(np.stack([m.global_ for m in models]).astype(np.float32))
        return cls(flat, [m.cad_id for m in models])

    @classmethod
    def for_search(cls, flat: faiss.Index, cad_ids: list[str]) -> "_Rows":
        """Rows to search, of the kind the configured search picks for their number: `flat`
        itself, or an approximate index built from its descriptors."""
        config = search_index.current()
        kind = config.kind_for(flat.ntotal)
        if kind == "flat":
            return cls(flat, cad_ids, config)
        descriptors = flat.reconstruct_n(0, flat.ntotal)
        return cls(search_index.build(descriptors, kind, config), cad_ids, config)

    def append(self, model: CadModel) -> int:
        search_index.one_thread()
        with self.lock:
            row = self.faiss.ntotal
            self.faiss.add(model.global_.reshape(1, -1).astype(np.float32))
            self.cad_ids.append(model.cad_id)
        return row


class CategoryIndex:
    """The models of one category and nearest-neighbour search over their global descriptors.

    Never changed once built: `with_model` and `without` return a new snapshot that shares the
    unchanged rows (a delta; _Rows), and a request that holds this one keeps seeing exactly its
    models."""

    def __init__(self, data: CategoryData, faiss_index=None):
        if not data.models:
            raise ValueError(f"category {data.category!r} has no models")
        self.category = data.category
        self.symmetry_classes = data.symmetry_classes
        self.extractor = data.extractor
        self.scale = data.scale
        # Layered: a delta's snapshot copies these in O(sqrt(n)), not O(n) (index/layered.py).
        self._models: Layered[str, CadModel] = Layered({m.cad_id: m for m in data.models})
        flat = _Rows.of(data.models).faiss if faiss_index is None else faiss_index
        self._rows = _Rows.for_search(flat, [m.cad_id for m in data.models])
        self._row: Layered[str, int] = Layered({m.cad_id: r for r, m in enumerate(data.models)})
        self._live: np.ndarray | None = None  # None: rows 0..len-1, all of them live

    def __len__(self) -> int:
        return len(self._models)

    def __contains__(self, cad_id: str) -> bool:
        return cad_id in self._models

    @property
    def cad_ids(self) -> list[str]:
        return list(self._models)

    @property
    def lineage(self) -> object:
        """An object this snapshot shares with those derived from it by deltas (with_model,
        without) until a rebuild: what may be cached across them, and dropped with them."""
        return self._rows

    @property
    def data(self) -> CategoryData:
        return CategoryData(
            self.category, self.symmetry_classes, self.extractor,
            tuple(self._models.values()), self.scale,
        )  # fmt: skip

    def get(self, cad_id: str) -> CadModel:
        return self._models[cad_id]

    def search(self, descriptor: np.ndarray, k: int) -> list[tuple[str, float]]:
        """The k models nearest to descriptor (D,), as (cad_id, L2 distance), nearest first."""
        k = min(k, len(self._models))
        query = descriptor.reshape(1, -1).astype(np.float32)
        rows = self._rows
        search_index.one_thread()
        with rows.lock:
            if self._live is None and rows.faiss.ntotal == len(self._models):
                live, sel = None, None  # every row is this snapshot's
            else:
                live = self._bitmap()  # held while FAISS reads it
                sel = faiss.IDSelectorBitmap(len(live), faiss.swig_ptr(live))
            if rows.kind != "flat":  # approximate (search_index.py)
                n = len(self._models)
                sq_dist, idx = search_index.search(rows.faiss, query, k, rows.config, sel, n)
            elif sel is None:
                sq_dist, idx = rows.faiss.search(query, k)
            else:
                params = faiss.SearchParameters()
                params.sel = sel
                sq_dist, idx = rows.faiss.search(query, k, params=params)
        pairs = zip(sq_dist[0], idx[0], strict=True)
        ids = self._rows.cad_ids
        return [(ids[i], float(np.sqrt(max(d, 0.0)))) for d, i in pairs if i >= 0]

    def with_model(self, model: CadModel) -> "CategoryIndex":
        """A new snapshot with `model` added, or replacing the model of its cad_id (which keeps
        its place); this one is unchanged. O(1) in FAISS (one row appended), O(sqrt(n)) amortised
        in the model table; rebuilt from the live models when most rows are dead."""
        if model.category != self.category:
            raise ValueError(f"model {model.cad_id!r} is not of category {self.category!r}")
        ref = next(iter(self._models.values()))
        if (model.global_.shape, model.local_dim) != (ref.global_.shape, ref.local_dim):
            raise ValueError(f"model {model.cad_id!r}: features of other sizes than the category's")
        new = self._copy()
        new._models[model.cad_id] = model
        live = self._bitmap()
        old = new._row.get(model.cad_id)
        if old is not None:
            _clear(live, old)
        row = self._rows.append(model)
        new._row[model.cad_id] = row
        new._live = _set(live, row)
        return new._compacted()

    def without(self, cad_id: str) -> "CategoryIndex | None":
        """A new snapshot without `cad_id` (KeyError if absent); None when it was the last."""
        if cad_id not in self._models:
            raise KeyError(f"cad_id {cad_id!r} is not in category {self.category!r}")
        if len(self._models) == 1:
            return None
        new = self._copy()
        del new._models[cad_id]
        new._live = self._bitmap()
        _clear(new._live, new._row.pop(cad_id))
        return new._compacted()

    def _copy(self) -> "CategoryIndex":
        new = object.__new__(CategoryIndex)
        new.__dict__.update(self.__dict__)
        new._models, new._row = self._models.copy(), self._row.copy()
        return new

    def _bitmap(self) -> np.ndarray:
        """A copy of this snapshot's live rows, a little-endian bitmap (FAISS's
        IDSelectorBitmap); None stands for rows 0 to len - 1."""
        if self._live is not None:
            return self._live.copy()
        bits = np.zeros(-(-len(self._models) // 8) * 8, dtype=bool)
        bits[: len(self._models)] = True
        return np.packbits(bits, bitorder="little")

    def _compacted(self) -> "CategoryIndex":
        """Itself, or the same models on fresh rows once dead rows outnumber the live ones, once
        an IVF index has grown IVF_RETRAIN_GROWTH times the rows it was trained on, or once
        "auto" search calls for the other kind: flat past flat_max models, approximate again
        under half of it (so a size near the threshold does not rebuild at every delta)."""
        rows, n = self._rows, len(self._models)
        dead = rows.faiss.ntotal > 2 * n + 64
        growth = search_index.IVF_RETRAIN_GROWTH
        grown = rows.kind == "ivf" and rows.faiss.ntotal > growth * max(rows.built, 64)
        config = rows.config
        if config.kind == "auto" and rows.kind == "flat":
            resize = n > config.flat_max
        else:
            resize = config.kind == "auto" and 2 * n <= config.flat_max
        if dead or grown or resize:
            return CategoryIndex(self.data)
        return self


def _clear(bitmap: np.ndarray, row: int) -> None:
    bitmap[row >> 3] &= np.uint8(~(1 << (row & 7)) & 0xFF)


def _set(bitmap: np.ndarray, row: int) -> np.ndarray:
    """bitmap with `row` set, grown to hold it."""
    if (row >> 3) >= len(bitmap):
        bitmap = np.concatenate([bitmap, np.zeros((row >> 3) + 1 - len(bitmap), np.uint8)])
    bitmap[row >> 3] |= np.uint8(1 << (row & 7))
    return bitmap


class CadIndex:
    """All categories of one catalog, loaded in memory; `seq`: the catalog's last write that
    it holds (0: unknown)."""

    def __init__(self, categories: dict[str, CategoryIndex], seq: int = 0):
        self.categories = categories
        self.seq = seq

    @classmethod
    def load(cls, index_dir: Path | str) -> "CadIndex":
        index_dir = Path(index_dir)
        manifest = read_manifest(index_dir)
        cats = {
            name: CategoryIndex(*_read_folder(index_dir / entry["dir"], lazy=True))
            for name, entry in sorted(manifest["categories"].items())
        }
        return cls(cats, manifest.get("seq", 1))


def read_category(index_dir: Path | str, category: str) -> CategoryData:
    """One category of the index at index_dir, as written; KeyError if it has none such."""
    index_dir = Path(index_dir)
    entry = read_manifest(index_dir)["categories"].get(category)
    if entry is None:
        raise KeyError(f"category {category!r} is not in the index at {index_dir}")
    return _read_folder(index_dir / entry["dir"])[0]


def read_manifest(index_dir: Path) -> dict:
    path = index_dir / MANIFEST
    if not path.is_file():
        raise FileNotFoundError(
            f"{index_dir} is not a corsair index (no {MANIFEST}); build one with "
            "`corsair index build` or `corsair index demo`"
        )
    manifest = json.loads(path.read_text())
    if manifest.get("format") != FORMAT:
        raise ValueError(f"{path}: index format {manifest.get('format')!r}, expected {FORMAT}")
    return manifest


def _read_folder(folder: Path, lazy: bool = False) -> tuple[CategoryData, faiss.Index]:
    """One category folder. lazy: the models' points and local features stay in the files,
    read when a model's are (index/model_cache.py); else every array is read now (a write)."""
    meta = json.loads((folder / "meta.json").read_text())
    faiss_index = faiss.read_index(str(folder / "global.faiss"))
    descriptors = faiss_index.reconstruct_n(0, faiss_index.ntotal)
    offsets = np.cumsum([0] + [r["n_points"] for r in meta["models"]])
    heavy = _stored_arrays(folder, meta, offsets) if lazy else _held_arrays(folder, offsets)
    models = tuple(
        CadModel(
            r["cad_id"],
            meta["category"],
            r["source"],
            xyz,
            local,
            descriptors[i],
            r.get("symmetry_classes"),  # absent from indexes written before per-model G
            r.get("version", 1),  # absent from indexes written before versions
            stored=stored,
        )
        for (i, r), (xyz, local, stored) in zip(enumerate(meta["models"]), heavy, strict=True)
    )
    data = CategoryData(
        meta["category"], meta["symmetry_classes"], meta["extractor"], models,
        meta.get("scale", 1.0),
    )  # fmt: skip
    return data, faiss_index


def _held_arrays(folder: Path, offsets: np.ndarray) -> Iterator[tuple]:
    """(xyz, local) of each model, every array read now."""
    points = np.load(folder / "points.npy")
    local = np.load(folder / "local.npy")
    for i in range(len(offsets) - 1):
        yield points[offsets[i] : offsets[i + 1]], local[offsets[i] : offsets[i + 1]], None


def _stored_arrays(folder: Path, meta: dict, offsets: np.ndarray) -> Iterator[tuple]:
    """(None, None, stored) of each model: its arrays read from the folder when needed."""
    source = FolderArrays(folder)
    for i, r in enumerate(meta["models"]):
        n, version = int(offsets[i + 1] - offsets[i]), r.get("version", 1)
        ref = StoredArrays(source, r["cad_id"], version, n, source.local_dim, int(offsets[i]))
        yield None, None, ref


@contextmanager
def _locked(index_dir: Path) -> Iterator[None]:
    """Serialise writers of one index folder (processes and threads)."""
    with open(index_dir / ".lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(lock, fcntl.LOCK_UN)


def _write_category_folder(folder: Path, data: CategoryData) -> None:
    folder.mkdir(parents=True)
    records = [
        {
            "cad_id": m.cad_id,
            "source": m.source,
            "n_points": m.n_points,
            "symmetry_classes": m.symmetry_classes,
            "version": m.version,
        }
        for m in data.models
    ]
    meta = {
        "category": data.category,
        "symmetry_classes": data.symmetry_classes,
        "scale": data.scale,
        "extractor": data.extractor,
        "models": records,
    }
    xyz, local = [], []
    for start in range(0, len(data.models), _READ_BATCH):
        batch = data.models[start : start + _READ_BATCH]
        model_cache.prefetch(batch)  # a lazily read source (a database): one query per batch
        for x, f in (m.arrays() for m in batch):
            xyz.append(x)
            local.append(f)
    np.save(folder / "points.npy", np.concatenate(xyz).astype(np.float32))
    np.save(folder / "local.npy", np.concatenate(local).astype(np.float32))
    faiss.write_index(_Rows.of(data.models).faiss, str(folder / "global.faiss"))
    (folder / "meta.json").write_text(json.dumps(meta, indent=2))
    fsync_files(folder)  # make the data durable before the manifest points at it
    fsync_dir(folder.parent)  # and the folder's own entry


def write_category(index_dir: Path | str, data: CategoryData) -> None:
    """Add or replace one category of the index at index_dir (created if missing), atomically."""
    if not data.models:
        raise ValueError(f"category {data.category!r}: no models to write")
    index_dir = Path(index_dir)
    index_dir.mkdir(parents=True, exist_ok=True)
    with _locked(index_dir):
        manifest = _manifest_or_new(index_dir)
        version = _next_seq(manifest)
        models = tuple(m.with_version(version) for m in data.models)
        _replace_category(index_dir, manifest, dataclasses.replace(data, models=models))


def upsert_models(
    index_dir: Path | str,
    category: str,
    models: tuple[CadModel, ...],
    *,
    symmetry_classes: int,
    extractor: dict,
    scale: float = 1.0,
    if_match: IfMatch = None,
) -> tuple[CategoryData, tuple[str, ...]]:
    """Add `models` to `category`, replacing those of the same cad_id, atomically.

    A missing category (or index) is created with `symmetry_classes`, `extractor` and `scale`; an
    existing one keeps its own G and must have been built by the same extractor
    (EXTRACTOR_IDENTITY) with the same feature sizes, at the same scale, else ValueError.
    Replaced models keep their place, new ones go last; every model written gets this write's
    version. `if_match` is checked against each model's current version under the lock
    (VersionMismatch). Returns the category as written and the cad_ids that were replaced.
    """
    if not models:
        raise ValueError(f"category {category!r}: no models to add")
    if len({m.cad_id for m in models}) != len(models):
        raise ValueError("the models to add must have distinct cad_ids")
    if any(m.category != category for m in models):
        raise ValueError(f"every model to add to {category!r} must have category {category!r}")
    index_dir = Path(index_dir)
    index_dir.mkdir(parents=True, exist_ok=True)
    with _locked(index_dir):
        manifest = _manifest_or_new(index_dir)
        entry = manifest["categories"].get(category)
        if entry is None:
            old = CategoryData(category, symmetry_classes, extractor, (), scale)
        else:
            old = _read_folder(index_dir / entry["dir"])[0]
            _check_same_features(old, models, extractor)
            if not np.isclose(old.scale, scale, rtol=1e-9):
                raise ValueError(
                    f"category {category!r} is stored at scale {old.scale:g}; the models to add "
                    f"were encoded at {scale:g}"
                )
        current = {m.cad_id: m.version for m in old.models}
        for m in models:
            _check_if_match(if_match, category, m.cad_id, current.get(m.cad_id))
        version = _next_seq(manifest)
        new = {m.cad_id: m.with_version(version) for m in models}
        replaced = tuple(m.cad_id for m in old.models if m.cad_id in new)
        kept = [new.pop(m.cad_id, m) for m in old.models]
        models_out = (*kept, *new.values())
        data = CategoryData(category, old.symmetry_classes, old.extractor, models_out, old.scale)
        folder = _replace_category(index_dir, manifest, data)
        data = _reopened(folder, data, seed=set(m.cad_id for m in models))
    return data, replaced


def delete_model(
    index_dir: Path | str, category: str, cad_id: str, if_match: IfMatch = None
) -> CategoryData | None:
    """Remove one model, atomically; KeyError if absent, VersionMismatch if its version does not
    satisfy `if_match`. Removing the last model of a category removes the category: returns
    the category as written, or None when it is gone."""
    index_dir = Path(index_dir)
    with _locked(index_dir):
        manifest = read_manifest(index_dir)
        entry = manifest["categories"].get(category)
        if entry is None:
            raise KeyError(f"category {category!r} is not in the index at {index_dir}")
        old = _read_folder(index_dir / entry["dir"])[0]
        current = {m.cad_id: m.version for m in old.models}
        if cad_id not in current:
            raise KeyError(f"cad_id {cad_id!r} is not in category {category!r}")
        _check_if_match(if_match, category, cad_id, current[cad_id])
        _next_seq(manifest)
        models = tuple(m for m in old.models if m.cad_id != cad_id)
        if not models:
            del manifest["categories"][category]
            _commit(index_dir, manifest)
            return None
        data = CategoryData(category, old.symmetry_classes, old.extractor, models, old.scale)
        data = _reopened(_replace_category(index_dir, manifest, data), data, seed=set())
    return data


def _check_same_features(old: CategoryData, models: tuple[CadModel, ...], extractor: dict) -> None:
    """Refuse models whose features cannot be compared with those of the category."""
    if any(old.extractor.get(k) != extractor.get(k) for k in EXTRACTOR_IDENTITY):
        theirs = ", ".join(f"{k}={old.extractor.get(k)!r}" for k in EXTRACTOR_IDENTITY)
        ours = ", ".join(f"{k}={extractor.get(k)!r}" for k in EXTRACTOR_IDENTITY)
        raise ValueError(f"category {old.category!r} was built with {theirs}, not {ours}")
    ref = old.models[0]
    for m in models:
        if m.local.shape[1:] != ref.local.shape[1:] or m.global_.shape != ref.global_.shape:
            raise ValueError(
                f"model {m.cad_id!r}: features of sizes {m.local.shape[1:]}, {m.global_.shape} "
                f"do not match category {old.category!r} ({ref.local.shape[1:]}, "
                f"{ref.global_.shape})"
            )


def _check_if_match(if_match: IfMatch, category: str, cad_id: str, current: int | None) -> None:
    if if_match is None:
        return
    if current is None or (if_match != "*" and current not in if_match):
        raise VersionMismatch(category, cad_id, current)


def _manifest_or_new(index_dir: Path) -> dict:
    if (index_dir / MANIFEST).exists():
        return read_manifest(index_dir)
    return {"format": FORMAT, "seq": 0, "categories": {}}


def _next_seq(manifest: dict) -> int:
    """Count one more write in `manifest` (committed with it); returns that write's seq."""
    manifest["seq"] = manifest.get("seq", 1) + 1  # no seq: written before versions, all at 1
    return manifest["seq"]


def _replace_category(index_dir: Path, manifest: dict, data: CategoryData) -> Path:
    """Write data to a fresh folder, then point the manifest at it (the caller holds the lock);
    returns the folder."""
    folder = _add_category_folder(index_dir, manifest, data)
    _commit(index_dir, manifest)
    return folder


def _add_category_folder(index_dir: Path, manifest: dict, data: CategoryData) -> Path:
    """Write data to a fresh folder and name it in `manifest` (not yet committed); returns the
    folder."""
    folder_name = f"{data.category}.{secrets.token_hex(6)}"
    _write_category_folder(index_dir / folder_name, data)
    manifest["categories"][data.category] = {
        "dir": folder_name,
        "count": len(data.models),
        "extractor": data.extractor["name"],
    }
    return index_dir / folder_name


def _reopened(folder: Path, written: CategoryData, seed: set[str]) -> CategoryData:
    """The category just written to `folder`, as an index reads it (its arrays stay in the
    files; the caller still holds the lock, so the folder is there), with the arrays of the
    models named in `seed`, in hand, put in the cache."""
    data = _read_folder(folder, lazy=True)[0]
    held = {m.cad_id: m for m in written.models if m.cad_id in seed}
    for m in data.models:
        if m.cad_id in held and m.stored is not None:
            m.stored.seed(held[m.cad_id].arrays())
    return data


def _commit(index_dir: Path, manifest: dict) -> None:
    """The one step that makes a write visible: replace manifest.json, then tidy up."""
    _write_json_atomic(index_dir / MANIFEST, manifest)
    _remove_unreferenced(index_dir, manifest)


def _remove_unreferenced(index_dir: Path, manifest: dict) -> None:
    """Delete category folders the manifest no longer names (replaced, or left by a crash)."""
    live = {entry["dir"] for entry in manifest["categories"].values()}
    for path in index_dir.iterdir():
        if path.is_dir() and "." in path.name and path.name not in live:
            shutil.rmtree(path, ignore_errors=True)


def write_catalog(
    index_dir: Path | str, categories: tuple[CategoryData, ...], *, keep_versions: bool = True
) -> int:
    """Make the index at index_dir hold exactly `categories` (its other categories are
    removed), in one atomic manifest replacement; returns the write's seq.

    Versions are kept as they are in `categories` when that cannot reuse one (every model's
    version is above the index's seq: a new or never-written index), and the manifest's seq
    becomes the highest of them; otherwise every model gets this write's seq, as in
    write_category. Used to copy a catalog from another store (index/migrate.py)."""
    if any(not data.models for data in categories):
        raise ValueError("every category to write needs models")
    index_dir = Path(index_dir)
    index_dir.mkdir(parents=True, exist_ok=True)
    with _locked(index_dir):
        manifest = _manifest_or_new(index_dir)
        old_seq = manifest.get("seq", 1)  # 0: a new index
        versions = [m.version for data in categories for m in data.models]
        seq = _next_seq(manifest)
        if keep_versions and min(versions, default=seq) > old_seq:
            seq = manifest["seq"] = max(seq, *versions)
        else:
            categories = tuple(
                dataclasses.replace(d, models=tuple(m.with_version(seq) for m in d.models))
                for d in categories
            )
        manifest["categories"] = {}
        for data in categories:
            _add_category_folder(index_dir, manifest, data)
        _commit(index_dir, manifest)
    return seq

"""The CAD library as a service: list, read, add or replace, and delete models, without the web.

A write encodes the model, persists it through the catalog store (index/stores.py: the index
folder, or PostgreSQL) and only then swaps the pipeline's in-memory index for a new one: with the
folder store, the category as written; with PostgreSQL, the old one with this model added or
removed (a delta, service/reload.py Deltas). A CategoryIndex is never changed in place, so
requests in flight keep their snapshot. Writers in this process are serialised by a lock; the
store serialises them across processes (an flock, or PostgreSQL's advisory lock).

Every write stores a new version of its model; a write's If-Match (service/versions.py) is
checked by the store against the stored model, under its lock, so a write by another replica
that this one has not loaded yet still fails the check.
"""

import contextlib
import re
import weakref
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from index.idempotency import Answer, KeyReused
from index.store import CadIndex, CadModel, CategoryIndex, VersionMismatch
from index.stores import CatalogStore, Deleted, Upserted, open_store
from service.errors import (
    Conflict,
    IdempotencyKeyReused,
    IndexMismatch,
    InvalidPointCloud,
    InvalidRequest,
    PreconditionFailed,
    UnknownCategory,
    UnknownModel,
)
from service.features.base import FeatureExtractor, category_scale
from service.pipeline import Pipeline
from service.pointcloud.validation import as_points
from service.reload import Deltas
from service.versions import IfMatchTags, etag, versions

# cad_ids and category names become file and folder names: no separators, no leading dot.
NAME_PATTERN = r"^[A-Za-z0-9][A-Za-z0-9._-]{0,127}$"
_NAME = re.compile(NAME_PATTERN)


def check_name(kind: str, value: str) -> str:
    """`value` if it is a safe cad_id or category name, else InvalidRequest saying why."""
    if not _NAME.fullmatch(value):
        shown = value if len(value) <= 40 else value[:40] + "..."
        raise InvalidRequest(
            f"{kind} {shown!r} is not allowed: use 1 to 128 letters, digits, '.', '_' or '-', "
            "starting with a letter or digit"
        )
    return value


@dataclass(frozen=True)
class ModelWrite:
    model: CadModel
    created: bool  # False: a model with that cad_id was replaced
    category_created: bool


class CadLibrary:
    """Reads and writes the CAD models of `pipeline`'s catalog through `store` (default: the
    one `settings.catalog_location` names, opened here and closed by close())."""

    def __init__(
        self, pipeline: Pipeline, store: CatalogStore | None = None, deltas: Deltas | None = None
    ):
        self.pipeline = pipeline
        # Shared with the reload watcher: a reload never swaps in an index older than a write.
        self._lock = pipeline.write_lock
        settings = pipeline.settings
        self._owns_store = store is None
        self.store = store or open_store(
            settings.catalog_location,
            ttl_s=settings.idempotency.ttl_s,
            max_keys=settings.idempotency.max_keys,
        )
        # Applies this library's writes and the change feed's (service/reload.py) alike.
        self.deltas = deltas or Deltas(pipeline)

    def close(self) -> None:
        if self._owns_store:
            self.store.close()

    def models(
        self, category: str | None = None, offset: int = 0, limit: int | None = None
    ) -> tuple[int, list[CadModel]]:
        """(how many models there are, of `category` when given; the page [offset, offset +
        limit) of them), ordered by category then cad_id. Each snapshot of a category is sorted
        once, on its first listing, not on every page."""
        index = self.pipeline.index  # one snapshot for the whole answer
        if category:
            cats = [self.pipeline.category(category, index)]
        else:
            cats = [cat for _, cat in sorted(index.categories.items())]
        total = sum(len(cat) for cat in cats)
        want = max(0, total - offset) if limit is None else limit
        page: list[CadModel] = []
        for cat in cats:  # `offset` within this category; whole categories before it skipped
            if offset < len(cat) and len(page) < want:
                page.extend(_sorted(cat)[offset : offset + want - len(page)])
            offset = max(0, offset - len(cat))
        return total, page

    def get(self, cad_id: str, category: str | None = None) -> CadModel:
        return self._find(self.pipeline.index, cad_id, category).get(cad_id)

    def points(self, cad_id: str, category: str | None = None) -> tuple[CadModel, np.ndarray]:
        """The model and its stored points in query units (the index keeps them divided by
        the category's scale): its own frame, what a registration's R, p pose."""
        cat = self._find(self.pipeline.index, cad_id, category)
        model = cat.get(cad_id)
        return model, model.xyz * np.float32(cat.scale)

    def add(
        self,
        cad_id: str,
        category: str,
        points,
        symmetry_classes: int | None = None,
        source: str = "http-upload",
        if_match: IfMatchTags | None = None,
    ) -> ModelWrite:
        """Encode `points` (array-like N x 3, the CAD model's own frame and units, or an
        upload's ValidatedPoints, which as_points only counts) and store it as `cad_id` of
        `category`, replacing a model of that id; a new category is created with
        G = `symmetry_classes` if given, else the configured G of that category name.
        PreconditionFailed when `if_match` does not name the model's current version."""
        check_name("cad_id", cad_id)
        check_name("category", category)
        if symmetry_classes is not None and not 1 <= symmetry_classes <= 8:
            raise InvalidRequest(
                f"symmetry_classes must be between 1 and 8; got {symmetry_classes}"
            )
        limits = self.pipeline.settings.limits
        xyz = as_points(points, min_points=limits.min_points, max_points=limits.max_points)
        matching = self.pipeline.settings.matching
        g = matching.symmetry_classes.get(category, matching.default_symmetry_classes)
        with self._writing():
            extractor = self.pipeline.extractor_for(category)
            # An existing category keeps its scale; a new one takes this model's. A category
            # this replica has not seen yet may exist in the store (another replica's): its
            # stored scale, and when another replica created it just now, the write is
            # encoded again at the scale that replica stored.
            current = self.pipeline.index.categories.get(category)
            scale = current.scale if current is not None else self._stored_scale(category)
            for last_try in (current is not None, True):
                if scale is None:
                    try:
                        scale = category_scale([xyz])
                    except ValueError as exc:  # every point at one spot: no size to scale by
                        raise InvalidPointCloud(f"points: {exc}") from None
                model = self._encode(
                    extractor, cad_id, category, xyz / scale, symmetry_classes, source
                )
                try:
                    out = self.store.upsert(
                        model,
                        symmetry_classes=g if symmetry_classes is None else symmetry_classes,
                        extractor=extractor.describe(),
                        scale=scale,
                        if_match=versions(if_match, category, cad_id),
                    )
                    break
                except VersionMismatch as exc:
                    raise _precondition_failed(exc) from None
                except ValueError as exc:  # the stored category holds other features
                    stored = None if last_try else self._stored_scale(category)
                    if stored is None or np.isclose(stored, scale, rtol=1e-9):
                        raise IndexMismatch(str(exc)) from None
                    scale = stored
            self._apply_upsert(out)
        return ModelWrite(out.model, out.created, out.category_created)

    def _writing(self):
        """What a write holds from reading the index to applying its change: the folder store's
        writes hold the pipeline's write lock (two writers of one process must swap in their
        categories in the order they wrote them). A database's hold nothing, so the change
        feed applies other replicas' writes while this one encodes and commits; each delta
        takes the lock itself and is applied once, in seq order, whatever the threads' order."""
        return self._lock if self.store.feed == "poll" else contextlib.nullcontext()

    def _stored_scale(self, category: str) -> float | None:
        header = self.store.category_header(category)
        return None if header is None else float(header[2])

    def _apply_upsert(self, out: Upserted) -> None:
        if out.category is not None:  # the folder store: the whole category as written
            self._swap(out.category.category, CategoryIndex(out.category))
        else:  # a delta; a category new to this replica takes its stored G and scale
            category = out.model.category
            self.deltas.upserted(out.model, out.seq, lambda: self.store.category_header(category))

    @staticmethod
    def _encode(
        extractor: FeatureExtractor,
        cad_id: str,
        category: str,
        xyz,
        symmetry_classes: int | None,
        source: str,
    ) -> CadModel:
        """Canonical-scale points -> the model as stored: downsampled xyz and the features of
        its category's extractor (the one its queries are encoded with)."""
        f = extractor.extract(xyz)
        return CadModel(cad_id, category, source, f.xyz, f.local, f.global_, symmetry_classes)

    def delete(
        self, cad_id: str, category: str | None = None, if_match: IfMatchTags | None = None
    ) -> str:
        """Remove a model; returns its category, which is gone if that was its last model.
        PreconditionFailed when `if_match` does not name the model's current version."""
        check_name("cad_id", cad_id)
        if category is not None:
            check_name("category", category)
        with self._writing():
            category = self._holder(cad_id, category)
            try:
                out = self.store.delete(
                    category, cad_id, if_match=versions(if_match, category, cad_id)
                )
            except VersionMismatch as exc:
                raise _precondition_failed(exc) from None
            except KeyError:  # another process removed it first
                raise UnknownModel(f"cad_id {cad_id!r} is not in category {category!r}") from None
            self._apply_delete(out)
        return category

    def _holder(self, cad_id: str, category: str | None) -> str:
        """The category to delete cad_id from: this replica's index's, or the store's (a model
        another replica added, which this one has not loaded yet, is not a false 404)."""
        try:
            return self._find(self.pipeline.index, cad_id, category).category
        except (UnknownModel, UnknownCategory):
            held = [c for c in self.store.categories_of(cad_id) if category in (None, c)]
            if not held:
                raise
        if len(held) > 1:
            raise Conflict(
                f"cad_id {cad_id!r} is in several categories ({', '.join(held)}); "
                "pass ?category= to choose one"
            )
        return held[0]

    def _apply_delete(self, out: Deleted) -> None:
        if self.store.feed == "poll":  # the folder store: the category as written, or none
            self._swap(out.category, None if out.data is None else CategoryIndex(out.data))
        else:
            self.deltas.deleted(out.category, out.cad_id, out.seq)

    def once(self, key: str, request: str, write: Callable[[], Answer]) -> tuple[Answer, bool]:
        """`write()`'s answer, or the one remembered for `key` (and True: replayed) when it was
        first used for the same `request` hash (index/idempotency.py)."""
        try:
            return self.store.once(key, request, write)
        except KeyReused as exc:
            raise IdempotencyKeyReused(f"{exc}; send a fresh key for a new upload") from None

    def _find(self, index: CadIndex, cad_id: str, category: str | None) -> CategoryIndex:
        """The category holding cad_id: the one named, or the only one that has it."""
        if category is not None:
            cat = self.pipeline.category(category)
            if cad_id not in cat:
                raise UnknownModel(f"cad_id {cad_id!r} is not in category {category!r}")
            return cat
        holders = [c for _, c in sorted(index.categories.items()) if cad_id in c]
        if not holders:
            raise UnknownModel(f"cad_id {cad_id!r} is not in the index")
        if len(holders) > 1:
            names = ", ".join(c.category for c in holders)
            raise Conflict(
                f"cad_id {cad_id!r} is in several categories ({names}); "
                "pass ?category= to choose one"
            )
        return holders[0]

    def _swap(self, category: str, cat: CategoryIndex | None) -> None:
        """Serve a new CadIndex with `category` replaced (or removed, when cat is None)."""
        self.deltas.swap(category, cat)


def _precondition_failed(exc: VersionMismatch) -> PreconditionFailed:
    where = f"model {exc.cad_id!r} of category {exc.category!r}"
    if exc.current is None:
        return PreconditionFailed(f"{where} does not exist; If-Match needs a current version")
    tag = etag(exc.category, exc.cad_id, exc.current)
    return PreconditionFailed(
        f"{where} is at version {exc.current} (ETag {tag}), which If-Match does not name"
    )


# Each category snapshot's models by cad_id, made on its first listing.
_listings: "weakref.WeakKeyDictionary[CategoryIndex, list[CadModel]]" = weakref.WeakKeyDictionary()


def _sorted(cat: CategoryIndex) -> list[CadModel]:
    ordered = _listings.get(cat)
    if ordered is None:
        ordered = _listings[cat] = [cat.get(i) for i in sorted(cat.cad_ids)]
    return ordered

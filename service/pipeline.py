"""Retrieval and registration, end to end, without the web (the CLI, tests and benchmarks call it
directly). Built once, shared by threads, holds no per-request state."""

import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass, field, replace

import numpy as np

from index.store import CadIndex, CadModel, CategoryIndex
from service.errors import IndexMismatch, InvalidRequest, UnknownCategory, UnknownModel
from service.factories import Extractors, get_engine, get_extractors, limit_blas_threads
from service.features.base import FeatureExtractor, Features
from service.pointcloud import as_points
from service.quality import assess, extent_warning
from service.registration.engine import RegisterOptions, RegistrationEngine, RegistrationResult
from service.rerank import RerankParams, ShapeReranker
from service.settings import Settings
from service.timing import Stopwatch


@dataclass(frozen=True)
class Hit:
    cad_id: str
    distance: float  # L2 distance between global descriptors
    chamfer: float | None = None  # aligned Chamfer distance of the re-ranking (rerank.py)


@dataclass(frozen=True)
class Retrieval:
    category: str
    hits: tuple[Hit, ...]
    warnings: tuple[str, ...] = ()
    timing_ms: dict[str, float] = field(default_factory=dict)


@dataclass(frozen=True)
class Attempt:
    """One registered candidate model (the winner and the others of top_k)."""

    cad_id: str
    retrieval_distance: float | None  # None when the caller named the model
    result: RegistrationResult


@dataclass(frozen=True)
class Registration:
    """Pose of CAD model `best.cad_id` in the query frame: ``query ≈ R @ cad + p``."""

    category: str
    status: str  # "ok" | "low_confidence" | "failed"
    reason: str
    best: Attempt
    others: tuple[Attempt, ...]  # the other top_k candidates, best SCD first
    retrieval_margin: float | None  # second-best minus best retrieval (Chamfer) distance
    warnings: tuple[str, ...] = ()
    timing_ms: dict[str, float] = field(default_factory=dict)


def model_features(m: CadModel) -> Features:
    """A CAD model's features on its own arrays, which key the engine's per-model caches."""
    return Features(m.xyz, m.local, m.global_)


def unit_up(up) -> np.ndarray:
    """The gravity-up direction as a unit (3,) vector; InvalidRequest when it is not one."""
    vec = np.asarray(up, dtype=np.float64)
    ok = vec.shape == (3,) and np.isfinite(vec).all()
    norm = float(np.hypot.reduce(vec)) if ok else 0.0  # hypot: 1e308 entries do not overflow
    if norm < 1e-9:
        raise InvalidRequest(f"up must be 3 finite numbers, not all zero; got {up!r}")
    return vec / norm


class Pipeline:
    def __init__(
        self,
        index: CadIndex,
        extractors: Extractors,
        engine: RegistrationEngine,
        settings: Settings,
    ):
        self.index = index
        self.extractors = extractors
        self.engine = engine
        self.settings = settings
        limit_blas_threads(settings)  # process-wide: what serving runs with, eval and bench too
        r = settings.retrieval
        self.reranker = ShapeReranker(
            RerankParams(r.rerank_pool, r.rerank_points, r.rerank_descriptor_weight),
            engine.distance_field,
        )
        # Held by whoever writes the index folder and swaps the result in (the library) and by
        # the reload watcher while it swaps, so the two cannot interleave.
        self.write_lock = threading.RLock()
        self._check(index)

    def swap_index(self, index: CadIndex) -> None:
        """Serve `index` from now on. Requests in flight keep the snapshot they started with:
        they read `self.index` once, and an index is never modified in place."""
        self._check(index)
        self.index = index

    def _check(self, index: CadIndex) -> None:
        for name, cat in index.categories.items():
            check_compatible(cat, self.extractor_for(name))

    @classmethod
    def from_settings(cls, settings: Settings) -> "Pipeline":
        index = CadIndex.load(settings.index_dir)
        return cls(index, get_extractors(settings), get_engine(settings), settings)

    def indexed_models(self) -> Iterator[tuple[Features, int]]:
        """Every model of the served index, as features, with its G (symmetry classes)."""
        for cat in self.index.categories.values():
            for cad_id in cat.cad_ids:
                m = cat.get(cad_id)
                yield model_features(m), m.symmetry_classes or cat.symmetry_classes

    def extractor_for(self, category: str) -> FeatureExtractor:
        """The extractor that encodes `category`'s queries and models (features.models)."""
        return self.extractors.for_category(category)

    def category(self, name: str, index: CadIndex | None = None) -> CategoryIndex:
        categories = (index or self.index).categories
        if name not in categories:
            known = ", ".join(sorted(categories)) or "none"
            raise UnknownCategory(f"category {name!r} is not in the index; known: {known}")
        return categories[name]

    def encode(self, points, category: str, scale: float = 1.0) -> Features:
        """Validated query points -> features by the category's extractor, at its resolution,
        computed on the points divided by the category's scale (its canonical units)."""
        limits = self.settings.limits
        xyz = as_points(points, min_points=limits.min_points, max_points=limits.max_points)
        return self.extractor_for(category).extract(xyz / np.float32(scale))

    def search(
        self,
        cat: CategoryIndex,
        feats: Features,
        k: int,
        candidates: list[str] | None = None,
        watch: Stopwatch | None = None,
        up: np.ndarray | None = None,
    ) -> tuple[Hit, ...]:
        """The k best models: the nearest by global feature (Eq. 9), within `candidates` when
        given, then re-ranked by aligned Chamfer distance (rerank.py) when that is on, with
        upright poses when `up` (a unit vector) is given. Laps "retrieve" and "rerank"."""
        max_k = self.settings.retrieval.max_k
        if not 1 <= k <= max_k:
            raise InvalidRequest(f"k must be between 1 and {max_k}; got {k}")
        watch = watch or Stopwatch()
        rerank = self.reranker.enabled
        shortlist = max(k, self.reranker.params.pool) if rerank else k
        if candidates is None:
            hits = [Hit(i, d) for i, d in cat.search(feats.global_, shortlist)]
        else:
            pool = self._pool(cat, candidates)
            descriptors = np.stack([cat.get(i).global_ for i in pool])
            dist = np.linalg.norm(descriptors - feats.global_, axis=1)
            order = np.argsort(dist, kind="stable")[:shortlist]
            hits = [Hit(pool[i], float(dist[i])) for i in order]
        watch.lap("retrieve")
        if not rerank:
            return tuple(hits)
        models = [cat.get(h.cad_id) for h in hits]
        order, chamfer = self.reranker.rerank(
            feats, [model_features(m) for m in models],
            [h.distance for h in hits], up,
        )  # fmt: skip
        watch.lap("rerank")
        return tuple(replace(hits[i], chamfer=float(chamfer[i]) * cat.scale) for i in order[:k])

    def _pool(self, cat: CategoryIndex, candidates: list[str]) -> list[str]:
        limit = self.settings.retrieval.max_candidates
        if not 1 <= len(candidates) <= limit:
            raise InvalidRequest(
                f"candidates must list 1 to {limit} cad_ids; got {len(candidates)}"
            )
        missing = [i for i in candidates if i not in cat]
        if missing:
            shown = ", ".join(repr(i) for i in missing[:5])
            raise UnknownModel(f"candidates not in category {cat.category!r}: {shown}")
        return list(dict.fromkeys(candidates))  # unique, in the caller's order

    def retrieve(
        self,
        points,
        category: str,
        k: int | None = None,
        candidates: list[str] | None = None,
        up=None,
    ) -> Retrieval:
        """The k best models for `points`; `up`: the gravity-up direction in the query frame,
        which the re-ranking then uses (upright poses only)."""
        watch, cat = Stopwatch(), self.category(category)
        up = None if up is None else unit_up(up)
        feats = self.encode(points, category, cat.scale)
        watch.lap("encode")
        k = k or self.settings.retrieval.default_k
        hits = self.search(cat, feats, k, candidates, watch, up)
        warnings = tuple(w for w in [extent_warning(feats.xyz, cat)] if w)
        return Retrieval(category, hits, warnings, watch.done())

    def register(
        self,
        points,
        category: str,
        cad_id: str | None = None,
        *,
        top_k: int | None = None,
        candidates: list[str] | None = None,
        symmetry_classes: int | None = None,
        seed: int | None = None,
        refine: bool | None = None,
        up=None,
        time_budget_ms: float | None = None,
    ) -> Registration:
        """Retrieve (unless cad_id is given) and register; the best of top_k by SCD wins."""
        watch, index = Stopwatch(), self.index  # one index snapshot for the whole request
        cat = self.category(category, index)
        if cad_id is not None and cad_id not in cat:
            raise UnknownModel(f"cad_id {cad_id!r} is not in category {category!r}")
        if symmetry_classes is not None and not 1 <= symmetry_classes <= 8:
            raise InvalidRequest(
                f"symmetry_classes must be between 1 and 8; got {symmetry_classes}"
            )
        options = self._options(seed, refine, up, time_budget_ms)
        # Encode the query: local features F^X and global feature g^X.
        query = self.encode(points, category, cat.scale)
        watch.lap("encode")
        # Retrieve the top_k models in global-feature space, unless the caller named one.
        hits, margin = self._shortlist(cat, query, cad_id, top_k, candidates, watch, options.up)
        # Register them: symmetry-aided matching + RANSAC, the pose with the lowest SCD.
        models = [cat.get(cad) for cad, _ in hits]
        cads = [
            (model_features(m), symmetry_classes or m.symmetry_classes or cat.symmetry_classes)
            for m in models
        ]  # fmt: skip
        results, timing_ms = self.engine.register_many(query, cads, options)
        watch.add(timing_ms)
        attempts = [
            Attempt(cad, distance, result)
            for (cad, distance), result in zip(hits, results, strict=True)
        ]
        attempts.sort(key=lambda a: a.result.scd)  # failures (scd = inf) last, stable
        # Judged in canonical units (thresholds are in voxels), reported in the caller's.
        voxel = self.extractor_for(category).voxel_size
        status, reason = assess(attempts[0].result, self.settings, voxel)
        attempts = [replace(a, result=to_caller_units(a.result, cat.scale)) for a in attempts]
        warnings = [extent_warning(query.xyz, cat)]
        if any(a.result.timed_out for a in attempts):
            warnings.append(
                "the time budget ran out: RANSAC or the verification stopped early "
                "(results may vary)"
            )
        best, others = attempts[0], tuple(attempts[1:])
        return Registration(
            category, status, reason, best, others, margin, tuple(w for w in warnings if w),
            watch.done(),
        )  # fmt: skip

    def _options(self, seed, refine, up, time_budget_ms) -> RegisterOptions:
        limit = self.settings.limits.time_budget_ms
        budget = limit if time_budget_ms is None else min(time_budget_ms, limit)
        return RegisterOptions(
            seed=self.settings.ransac.seed if seed is None else seed,
            refine=True if refine is None else refine,
            up=None if up is None else unit_up(up),
            deadline=time.perf_counter() + budget / 1000.0,
        )

    def _shortlist(self, cat, query, cad_id, top_k, candidates, watch, up):
        """[(cad_id, retrieval distance or None)] to register, and the retrieval margin: the
        second's minus the best's aligned Chamfer distance when re-ranked (negative when the
        descriptor outvoted it), else their descriptor distances'."""
        if cad_id is not None:
            watch.lap("retrieve")
            return [(cad_id, None)], None
        r = self.settings.retrieval
        top_k = r.default_top_k if top_k is None else top_k
        if not 1 <= top_k <= r.max_top_k:
            raise InvalidRequest(f"top_k must be between 1 and {r.max_top_k}; got {top_k}")
        hits = self.search(cat, query, max(top_k, 2), candidates, watch, up)
        margin = None
        if len(hits) > 1:
            first, second = hits[0], hits[1]
            if first.chamfer is not None and second.chamfer is not None:
                margin = second.chamfer - first.chamfer
            else:
                margin = second.distance - first.distance
        return [(h.cad_id, h.distance) for h in hits[:top_k]], margin


def to_caller_units(result: RegistrationResult, scale: float) -> RegistrationResult:
    """A canonical-unit result with its lengths (p, SCDs) in the caller's units; R is unitless.
    The per-set candidates stay canonical: they are diagnostics."""
    return replace(
        result,
        translation=result.translation * scale,
        scd=result.scd * scale,
        scd_before_refine=result.scd_before_refine * scale,
        other_poses=tuple(
            replace(h, translation=h.translation * scale, scd=h.scd * scale)
            for h in result.other_poses
        ),
    )


def check_compatible(cat: CategoryIndex, extractor: FeatureExtractor) -> None:
    """Refuse an index whose features another extractor (or another voxel size) computed."""
    built, ours = cat.extractor, extractor.describe()
    keys = ("name", "version", "voxel_size")
    if any(built.get(k) != ours.get(k) for k in keys):
        raise IndexMismatch(
            f"category {cat.category!r} was indexed with "
            + ", ".join(f"{k}={built.get(k)!r}" for k in keys)
            + " but the service runs "
            + ", ".join(f"{k}={ours.get(k)!r}" for k in keys)
            + "; rebuild the index with `corsair index build` or change the feature settings"
        )

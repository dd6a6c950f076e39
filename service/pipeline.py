"""Retrieval and registration, end to end, without the web (the CLI, tests and benchmarks call it
directly), following Sec. IV of the paper: encode, retrieve, register, judge. Built once, shared
by threads, holds no per-request state."""

import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass, field, replace
from functools import partial

import numpy as np

from index import model_cache
from index.store import CadIndex, CategoryIndex
from index.stores import load_catalog
from service.errors import (
    IndexMismatch,
    InvalidRequest,
    UnknownCategory,
    UnknownModel,
)
from service.factories import (
    Extractors,
    configure_search,
    get_engine,
    get_extractors,
    limit_blas_threads,
)
from service.features.base import FeatureExtractor, Features
from service.pointcloud.validation import ValidatedPoints, as_points
from service.quality import assess, extent_warning
from service.registration.engine import RegistrationEngine
from service.registration.params import RegisterOptions
from service.registration.results import RegistrationResult
from service.retrieval.categories import (
    NEIGHBOURS,
    CategoryChoice,
    category_of,
    choose_category,
    no_category_needs_reranking,
)
from service.retrieval.rerank import RerankParams, ShapeReranker
from service.retrieval.search import Hit, Retriever, model_features, retrieval_margin
from service.scaling import FIXED, ScaleEstimation, scale_prior
from service.settings import Settings
from service.timing import Stopwatch
from service.units import hits_to_caller, result_to_caller, to_canonical


@dataclass(frozen=True)
class Retrieval:
    category: str
    hits: tuple[Hit, ...]
    warnings: tuple[str, ...] = ()
    timing_ms: dict[str, float] = field(default_factory=dict)
    category_choice: CategoryChoice | None = None  # None: the caller named the category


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
    category_choice: CategoryChoice | None = None  # None: the caller named the category


def unit_up(up) -> np.ndarray:
    """The gravity-up direction as a unit (3,) vector; InvalidRequest when it is not one."""
    vec = np.asarray(up, dtype=np.float64)
    ok = vec.shape == (3,) and np.isfinite(vec).all()
    norm = float(np.hypot.reduce(vec)) if ok else 0.0  # hypot: 1e308 entries do not overflow
    if norm < 1e-9:
        raise InvalidRequest(f"up must be 3 finite numbers, not all zero; got {up!r}")
    return vec / norm


TIMED_OUT = "the time budget ran out: RANSAC or the verification stopped early (results may vary)"


class Pipeline(ScaleEstimation):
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
        # The re-ranking reads the distance fields that registration verifies with: one
        # CadGeometry, one field per model.
        reranker = ShapeReranker(
            RerankParams(r.rerank_pool, r.rerank_points, r.rerank_descriptor_weight),
            engine.geometry.distance_field,
        )
        self.retriever = Retriever(r, reranker)
        # Held by whoever writes the index folder and swaps the result in (the library) and by
        # the reload watcher while it swaps, so the two cannot interleave.
        self.write_lock = threading.RLock()
        model_cache.ARRAYS.resize(int(settings.catalog.cache_mb * 2**20))  # process-wide
        engine.geometry.resize(int(settings.catalog.geometry_cache_mb * 2**20))
        self._check(index)

    @classmethod
    def from_settings(cls, settings: Settings) -> "Pipeline":
        configure_search(settings)  # process-wide: how the categories loaded next search
        index = load_catalog(settings.catalog_location)
        return cls(index, get_extractors(settings), get_engine(settings), settings)

    def swap_index(self, index: CadIndex) -> None:
        """Serve `index` from now on. Requests in flight keep the snapshot they started with:
        they read `self.index` once, and an index is never modified in place."""
        self._check(index)
        self.index = index

    def _check(self, index: CadIndex) -> None:
        for name, cat in index.categories.items():
            check_compatible(cat, self.extractor_for(name))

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
        computed in its canonical units (the points divided by the category's scale)."""
        limits = self.settings.limits
        xyz = as_points(points, min_points=limits.min_points, max_points=limits.max_points)
        return self.extractor_for(category).extract(to_canonical(xyz, scale))

    def retrieve(
        self,
        points,
        category: str | None,
        k: int | None = None,
        candidates: list[str] | None = None,
        up=None,
        scale: str = FIXED,
        scale_range=None,
    ) -> Retrieval:
        """The k best models for `points`; `up`: the gravity-up direction in the query frame,
        which the re-ranking then uses (upright poses only). category None: search every
        category and answer from the one that fits best (CategoryChoice). scale "estimate":
        each model's size in the query is searched within scale_range (Hit.scale)."""
        watch = Stopwatch()
        up = None if up is None else unit_up(up)
        k = k or self.settings.retrieval.default_k
        prior = scale_prior(scale, scale_range)
        if prior is not None:
            cat, hits, choice = self._retrieve_scaled(
                points, category, k, candidates, up, prior, watch
            )
            return Retrieval(
                cat.category, hits_to_caller(hits, cat.scale), (), watch.done(), choice
            )
        if category is None:
            no_category_needs_reranking(candidates, self.retriever.reranker.enabled)
            n = max(k, NEIGHBOURS)  # the first k do not depend on how many follow
            ranked = [
                (cat, query, self.retriever.search(cat, query, n, None, watch, up))
                for cat, query in self._encoded_per_category(points, self.index, watch)
            ]
            cat, query, hits, choice = choose_category(ranked)
            hits = hits[:k]
        else:
            cat, choice = self.category(category), None
            query = self.encode(points, category, cat.scale)
            watch.lap("encode")
            hits = self.retriever.search(cat, query, k, candidates, watch, up)
        warnings = tuple(w for w in [extent_warning(query.xyz, cat)] if w)
        return Retrieval(
            cat.category, hits_to_caller(hits, cat.scale), warnings, watch.done(), choice
        )

    def _encoded_per_category(
        self, points, index: CadIndex, watch: Stopwatch
    ) -> list[tuple[CategoryIndex, Features]]:
        """Every category of `index` with the query encoded for it: the points validated once,
        encoded once per distinct extractor and category scale. Laps "encode"."""
        if not index.categories:
            raise UnknownCategory("the index has no categories")
        limits = self.settings.limits
        xyz = ValidatedPoints(
            as_points(points, min_points=limits.min_points, max_points=limits.max_points)
        )
        encoded: dict[tuple[int, float], Features] = {}
        out = []
        for name in sorted(index.categories):
            cat = index.categories[name]
            key = (id(self.extractor_for(name)), cat.scale)
            if key not in encoded:
                encoded[key] = self.encode(xyz, name, cat.scale)
                watch.lap("encode")
            out.append((cat, encoded[key]))
        return out

    def register(
        self,
        points,
        category: str | None,
        cad_id: str | None = None,
        *,
        top_k: int | None = None,
        candidates: list[str] | None = None,
        symmetry_classes: int | None = None,
        seed: int | None = None,
        refine: bool | None = None,
        up=None,
        time_budget_ms: float | None = None,
        scale: str = FIXED,
        scale_range=None,
    ) -> Registration:
        """Retrieve (unless cad_id is given) and register; the best of top_k by SCD wins.
        category None: the category of cad_id, else the best-fitting one (CategoryChoice).
        scale "estimate": the model's size s in the query is estimated too, within
        scale_range ([lo, hi], default [0.5, 2]; service/scaling.py)."""
        watch, index = Stopwatch(), self.index  # one index snapshot for the whole request
        if category is None and cad_id is not None:
            category = category_of(cad_id, index)
        if category is None:
            no_category_needs_reranking(candidates, self.retriever.reranker.enabled)
        else:
            cat = self.category(category, index)
            if cad_id is not None and cad_id not in cat:
                raise UnknownModel(f"cad_id {cad_id!r} is not in category {category!r}")
        if symmetry_classes is not None and not 1 <= symmetry_classes <= 8:
            raise InvalidRequest(
                f"symmetry_classes must be between 1 and 8; got {symmetry_classes}"
            )
        options = self._options(seed, refine, up, time_budget_ms)
        prior = scale_prior(scale, scale_range)
        if prior is not None:
            return self._register_scaled(
                points, category, cad_id, top_k, candidates, symmetry_classes, options, prior,
                index, watch,
            )  # fmt: skip
        # Encode the query (Sec. IV-A): local features F^X and global feature g^X, in the
        # category's canonical units. Retrieve the top_k models in global-feature space (Sec.
        # IV-B, Eq. 9), re-ranked by aligned Chamfer distance, unless the caller named one.
        # Without a category: in every category, keeping the one whose few best models fit best.
        if category is None:
            search = partial(self.retriever.shortlist, top_k=top_k, candidates=None, watch=watch,
                             up=options.up, at_least=NEIGHBOURS)  # fmt: skip
            encoded = self._encoded_per_category(points, index, watch)
            ranked = [(cat, query, search(cat, query)) for cat, query in encoded]
            cat, query, hits, choice = choose_category(ranked)
            tried, margin = self._shortlisted(cat, hits, top_k)
        else:
            query = self.encode(points, category, cat.scale)
            watch.lap("encode")
            tried, margin = self._to_register(cat, query, cad_id, top_k, candidates, watch, options)
            choice = None
        # Register each (Sec. IV-C, D): symmetry-aided matching (Algorithm 1), RANSAC, and the
        # pose with the lowest single-direction Chamfer distance (SCD, Eq. 10); the lowest SCD
        # of all the models wins.
        cads = [self._model(cat, cad, symmetry_classes) for cad, _ in tried]
        results, timing_ms = self.engine.register_many(query, cads, options)
        watch.add(timing_ms)
        # Judge the winner in canonical units (the thresholds are in voxels); answer in the
        # caller's.
        return self._answer(cat, query, tried, results, margin, watch, choice)

    def _to_register(self, cat, query, cad_id, top_k, candidates, watch, options):
        """[(cad_id, retrieval distance or None)] to register, and the retrieval margin (in the
        caller's units; None when the caller named the model)."""
        if cad_id is not None:
            watch.lap("retrieve")
            return [(cad_id, None)], None
        hits = self.retriever.shortlist(cat, query, top_k, candidates, watch, options.up)
        return self._shortlisted(cat, hits, top_k)

    def _shortlisted(self, cat: CategoryIndex, hits: tuple[Hit, ...], top_k: int | None):
        shortlist = hits_to_caller(hits, cat.scale)
        top_k = self.settings.retrieval.default_top_k if top_k is None else top_k
        return [(h.cad_id, h.distance) for h in shortlist[:top_k]], retrieval_margin(shortlist)

    def _model(self, cat: CategoryIndex, cad_id: str, symmetry_classes: int | None):
        """A model's features and its G: the request's, else the model's own, else the
        category's."""
        m = cat.get(cad_id)
        # The arrays, held by the request until it answers: evicted from the cache meanwhile,
        # they stay alive for it (index/model_cache.py).
        xyz, local = m.arrays()
        features = Features(xyz, local, m.global_)
        return features, symmetry_classes or m.symmetry_classes or cat.symmetry_classes

    def _answer(
        self, cat, query, tried, results, margin, watch, choice, size=1.0, warning=""
    ) -> Registration:
        attempts = [
            Attempt(cad, distance, result)
            for (cad, distance), result in zip(tried, results, strict=True)
        ]
        attempts.sort(key=lambda a: a.result.scd)  # failures (scd = inf) last, stable
        voxel = self.extractor_for(cat.category).voxel_size
        status, reason = assess(attempts[0].result, self.settings, voxel)
        attempts = [
            replace(a, result=result_to_caller(a.result, cat.scale, size)) for a in attempts
        ]
        warnings = [extent_warning(query.xyz, cat), warning]
        if any(a.result.timed_out for a in attempts):
            warnings.append(TIMED_OUT)
        best, others = attempts[0], tuple(attempts[1:])
        return Registration(
            cat.category, status, reason, best, others, margin, tuple(w for w in warnings if w),
            watch.done(), choice,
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

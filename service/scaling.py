"""Registration with the model's size as an unknown (``"scale": "estimate"``): the answer is
``query ≈ s * R @ cad + p`` with s within the caller's prior range (relative to the catalog
model, in the shared units).

1. A coarse size from the query's extent (the category's canonical median model diagonal is 1;
   a partial view's extent underestimates it, so this only sets the scale at which the query is
   first encoded for the descriptor shortlist).
2. The re-ranking searches each shortlisted model's size over a geometric grid of the prior
   range (service/retrieval/scale_search.py), in the query's units.
3. The query is encoded again at the chosen size (the features depend on the voxel size, in
   model units), and the unchanged rigid engine registers it.
4. The winner is sized by the boxes (service/registration/extent_scale.py): the query's
   bounding-box diagonal along the registered model's axes over the model's own, within the
   range, and polished rigidly at that size. A catalog sizes its models by their boxes
   (ShapeNet's have a unit diagonal), so this is the size in the catalog's sense, free of the
   two instances' differences in shape that a fitted scale carries.
5. When that size is more than RESIZE from the one registered at, the query is encoded and
   registered again at it, and the pass with the lower SCD in the query's units answers.

With ``"scale": "fixed"`` (the default) none of this runs: the answer is the rigid one, to the bit.
"""

from dataclasses import dataclass, replace
from functools import partial
from typing import Any

import numpy as np

from index.store import CategoryIndex
from service.errors import InvalidRequest
from service.features.base import CANONICAL_DIAGONAL, Features, bbox_diagonal
from service.geometry.rigid import YawFit, kabsch
from service.pointcloud.validation import ValidatedPoints, as_points
from service.registration.extent_scale import size_by_extent
from service.retrieval.categories import NEIGHBOURS, choose_category, no_category_needs_reranking
from service.retrieval.scale_search import MAX_RANGE_RATIO, scale_grid
from service.retrieval.search import Hit, model_features
from service.timing import Stopwatch
from service.units import to_canonical

FIXED, ESTIMATE = "fixed", "estimate"
DEFAULT_RANGE = (0.5, 2.0)
RESIZE = 0.04  # the boxes' size this far (relative) from the size registered at: register again
EDGE = 0.01  # an estimate this near (relative) to an end of the range gets a warning


@dataclass(frozen=True)
class ScalePrior:
    """The range of s, the model's size in the query relative to the catalog model."""

    lo: float
    hi: float

    def grid(self) -> np.ndarray:
        return scale_grid(self.lo, self.hi)

    def clamp(self, s: float) -> float:
        return float(np.clip(s, self.lo, self.hi))

    def edge_warning(self, s: float) -> str:
        if self.lo < self.hi and (s <= self.lo * (1 + EDGE) or s >= self.hi * (1 - EDGE)):
            return (
                f"the estimated scale {s:.3g} is at an end of scale_range [{self.lo:g}, "
                f"{self.hi:g}]; the true size may lie beyond it"
            )
        return ""


def scale_prior(scale: str, scale_range) -> ScalePrior | None:
    """The request's prior on s (None: "fixed", the rigid answer); InvalidRequest for anything
    else than "fixed" or "estimate", and for a range that is not 0 < lo <= hi <= 16 lo."""
    if scale not in (FIXED, ESTIMATE):
        raise InvalidRequest(f'scale must be "fixed" or "estimate"; got {scale!r}')
    if scale == FIXED:
        if scale_range is not None:
            raise InvalidRequest(
                'scale_range is the prior of scale="estimate"; give both or neither'
            )
        return None
    lo, hi = DEFAULT_RANGE if scale_range is None else (float(x) for x in scale_range)
    if not (np.isfinite(lo) and np.isfinite(hi) and 0 < lo <= hi):
        raise InvalidRequest(f"scale_range must be [lo, hi] with 0 < lo <= hi; got {scale_range!r}")
    if hi > MAX_RANGE_RATIO * lo:
        raise InvalidRequest(
            f"scale_range spans at most a factor {MAX_RANGE_RATIO:g} "
            f"(hi <= {MAX_RANGE_RATIO:g} lo); got {scale_range!r}"
        )
    return ScalePrior(lo, hi)


class ScaleEstimation:
    """The "estimate" path of Pipeline.register and Pipeline.retrieve (a mixin of Pipeline)."""

    # What the mixin uses of Pipeline (declared for the type checker; Pipeline defines them).
    settings: Any
    index: Any
    retriever: Any
    engine: Any
    encode: Any
    extractor_for: Any
    category: Any
    _model: Any
    _shortlisted: Any
    _answer: Any

    def _scaled_hits(
        self, xyz, cat: CategoryIndex, cad_id, watch: Stopwatch, up, prior: ScalePrior, find
    ) -> tuple[Features, tuple[Hit, ...]]:
        """The query encoded at its coarse size, and the hits with each model's size
        (Hit.scale): find(query, grid)'s (a Retriever search), or cad_id's alone. Laps
        "encode" (and "rerank" for cad_id)."""
        canonical = to_canonical(xyz.xyz, cat.scale)
        coarse = prior.clamp(bbox_diagonal(canonical) / CANONICAL_DIAGONAL)
        first = self.extractor_for(cat.category).extract(canonical / np.float32(coarse))
        watch.lap("encode")
        # The re-ranking sees the query in canonical units: sizes and distances are its own.
        query = Features(first.xyz * np.float32(coarse), first.local, first.global_)
        if cad_id is not None:
            model = model_features(cat.get(cad_id))
            _, chamfer, size = self.retriever.reranker.rerank_scaled(
                query, [model], [0.0], prior.grid(), up
            )
            watch.lap("rerank")
            return first, (Hit(cad_id, 0.0, float(chamfer[0]), float(size[0])),)
        hits = find(cat, query, scales=prior.grid())
        return first, tuple(h if h.scale is not None else replace(h, scale=coarse) for h in hits)

    def _register_scaled(
        self, points, category, cad_id, top_k, candidates, symmetry_classes, options, prior,
        index, watch: Stopwatch,
    ):  # fmt: skip
        limits = self.settings.limits
        xyz = ValidatedPoints(
            as_points(points, min_points=limits.min_points, max_points=limits.max_points)
        )
        choice, margin = None, None
        # Retrieve with each model's size searched (or size the named model).
        if category is None:
            no_category_needs_reranking(candidates, self.retriever.reranker.enabled)
            if not index.categories:
                raise InvalidRequest("the index has no categories")
            find = partial(self.retriever.shortlist, top_k=top_k, candidates=None, watch=watch,
                           up=options.up, at_least=NEIGHBOURS)  # fmt: skip
            ranked = [
                (c, None, self._scaled_hits(xyz, c, None, watch, options.up, prior, find)[1])
                for _, c in sorted(index.categories.items())
            ]
            cat, _, hits, choice = choose_category(ranked)
        else:
            cat = index.categories[category]
            find = partial(self.retriever.shortlist, top_k=top_k, candidates=candidates,
                           watch=watch, up=options.up)  # fmt: skip
            _, hits = self._scaled_hits(xyz, cat, cad_id, watch, options.up, prior, find)
        if cad_id is not None:
            tried = [(cad_id, None)]
        else:
            tried, margin = self._shortlisted(cat, hits, top_k)
        size = float(hits[0].scale)
        cads = [self._model(cat, cad, symmetry_classes) for cad, _ in tried]
        query, results = self._register_at(xyz, cat, size, cads, options, prior, watch)
        moved = _winner(results)
        if moved.found and abs(moved.scale - 1) > RESIZE:
            again = prior.clamp(size * moved.scale)
            query2, results2 = self._register_at(xyz, cat, again, cads, options, prior, watch)
            # SCDs in the query's units: a pass at another size is no cheaper to fit.
            if _winner(results2).scd * again < moved.scd * size:
                size, query, results = again, query2, results2
        found = [r for r in results if r.found]
        best = min(found, key=lambda r: r.scd).scale * size if found else size
        edge = prior.edge_warning(best)
        return self._answer(cat, query, tried, results, margin, watch, choice, size, edge)

    def _register_at(self, xyz, cat, size, cads, options, prior, watch):
        """The query encoded at `size` (its units over the model's) and registered rigidly by
        the unchanged engine against `cads`; the winner then sized by the boxes (within the
        prior) and polished rigidly at that size: (query, results), each result's `scale`
        relative to `size`. Laps "encode" and "refine_scale"."""
        query = self.encode(xyz, cat.category, cat.scale * size)
        watch.lap("encode")
        results, timing_ms = self.engine.register_many(query, cads, options)
        watch.add(timing_ms)
        winner = min(range(len(cads)), key=lambda m: results[m].scd)
        p = self.engine.params
        fit = kabsch if options.up is None else YawFit(options.up)
        cad = cads[winner][0]
        results[winner] = size_by_extent(
            query.xyz, cad.xyz, self.engine.geometry.scorer(cad), results[winner],
            (prior.lo / size, prior.hi / size), p.icp_distance,
            p.icp_iterations if options.refine else 0, fit,
        )  # fmt: skip
        watch.lap("refine_scale")
        return query, results

    def _retrieve_scaled(self, points, category, k, candidates, up, prior, watch):
        """Pipeline.retrieve with each model's size searched: (category, hits, choice)."""
        limits = self.settings.limits
        xyz = ValidatedPoints(
            as_points(points, min_points=limits.min_points, max_points=limits.max_points)
        )
        if category is None:
            no_category_needs_reranking(candidates, self.retriever.reranker.enabled)
            if not self.index.categories:
                raise InvalidRequest("the index has no categories")
            find = partial(self.retriever.search, k=max(k, NEIGHBOURS), candidates=None,
                           watch=watch, up=up)  # fmt: skip
            ranked = [
                (c, None, self._scaled_hits(xyz, c, None, watch, up, prior, find)[1])
                for _, c in sorted(self.index.categories.items())
            ]
            cat, _, hits, choice = choose_category(ranked)
            return cat, hits[:k], choice
        cat = self.category(category)
        find = partial(self.retriever.search, k=k, candidates=candidates, watch=watch, up=up)
        return cat, self._scaled_hits(xyz, cat, None, watch, up, prior, find)[1], None


def _winner(results):
    return min(results, key=lambda r: r.scd)

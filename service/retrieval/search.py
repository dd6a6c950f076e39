"""The models to register: the descriptor's nearest (Eq. 9), within the caller's candidates when
given, re-ranked by aligned Chamfer distance, and the shortlist of /register with its margin.

Everything here is in the category's canonical units (service/units.py converts the answer)."""

from dataclasses import dataclass, replace

import numpy as np

from index.model_cache import prefetch
from index.store import CadModel, CategoryIndex
from service.errors import InvalidRequest, UnknownModel
from service.features.base import Features
from service.retrieval.rerank import ShapeReranker
from service.settings import RetrievalSettings
from service.timing import Stopwatch


@dataclass(frozen=True)
class Hit:
    cad_id: str
    distance: float  # L2 distance between global descriptors
    chamfer: float | None = None  # aligned Chamfer distance of the re-ranking (rerank.py)
    scale: float | None = None  # the model's size in the query, when the re-ranking searched it


def model_features(m: CadModel) -> Features:
    """A CAD model's features on its own arrays, which key the per-model caches."""
    return Features(m.xyz, m.local, m.global_)


class Retriever:
    def __init__(self, settings: RetrievalSettings, reranker: ShapeReranker):
        self.settings = settings
        self.reranker = reranker

    def search(
        self,
        cat: CategoryIndex,
        feats: Features,
        k: int,
        candidates: list[str] | None = None,
        watch: Stopwatch | None = None,
        up: np.ndarray | None = None,
        scales: np.ndarray | None = None,
    ) -> tuple[Hit, ...]:
        """The k best models: the nearest by global feature (Eq. 9), within `candidates` when
        given, then re-ranked by aligned Chamfer distance (rerank.py) when that is on, with
        upright poses when `up` (a unit vector) is given, and each model's size searched over
        `scales` when given (scale_search.py; Hit.scale). Laps "retrieve" and "rerank"."""
        max_k = self.settings.max_k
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
        shortlisted = [cat.get(h.cad_id) for h in hits]
        prefetch(shortlisted)  # the arrays the cache lacks, in one read per store that can
        models = [model_features(m) for m in shortlisted]
        distances = [h.distance for h in hits]
        if scales is not None:
            order, chamfer, sizes = self.reranker.rerank_scaled(
                feats, models, distances, scales, up
            )
            watch.lap("rerank")
            return tuple(
                replace(hits[i], chamfer=float(chamfer[i]), scale=float(sizes[i]))
                for i in order[:k]
            )
        order, chamfer = self.reranker.rerank(feats, models, distances, up)
        watch.lap("rerank")
        return tuple(replace(hits[i], chamfer=float(chamfer[i])) for i in order[:k])

    def shortlist(
        self,
        cat: CategoryIndex,
        query: Features,
        top_k: int | None,
        candidates: list[str] | None,
        watch: Stopwatch,
        up: np.ndarray | None,
        at_least: int = 2,
        scales: np.ndarray | None = None,
    ) -> tuple[Hit, ...]:
        """The models /register tries (top_k of them, the settings' default when None), and
        the runners-up behind them (at least `at_least` hits when the category has as many
        models): the retrieval margin needs the second, the category choice a few more. The
        first hits do not depend on how many follow."""
        top_k = self.settings.default_top_k if top_k is None else top_k
        if not 1 <= top_k <= self.settings.max_top_k:
            raise InvalidRequest(
                f"top_k must be between 1 and {self.settings.max_top_k}; got {top_k}"
            )
        return self.search(cat, query, max(top_k, at_least), candidates, watch, up, scales)

    def _pool(self, cat: CategoryIndex, candidates: list[str]) -> list[str]:
        limit = self.settings.max_candidates
        if not 1 <= len(candidates) <= limit:
            raise InvalidRequest(
                f"candidates must list 1 to {limit} cad_ids; got {len(candidates)}"
            )
        missing = [i for i in candidates if i not in cat]
        if missing:
            shown = ", ".join(repr(i) for i in missing[:5])
            raise UnknownModel(f"candidates not in category {cat.category!r}: {shown}")
        return list(dict.fromkeys(candidates))  # unique, in the caller's order


def retrieval_margin(hits: tuple[Hit, ...]) -> float | None:
    """The second hit's minus the best's aligned Chamfer distance when re-ranked (negative
    when the descriptor outvoted it), else their descriptor distances'; None for one hit."""
    if len(hits) < 2:
        return None
    first, second = hits[0], hits[1]
    if first.chamfer is not None and second.chamfer is not None:
        return second.chamfer - first.chamfer
    return second.distance - first.distance

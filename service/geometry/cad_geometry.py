"""What retrieval and registration look up in each CAD model's geometry: its nearest-point
search (the exact SCD, ICP) and its truncated distance field (the coarse scores of screening,
verification and re-ranking). Computed once per model and shared: the re-ranking and the engine
read the same fields.

Kept in an LRU bounded in bytes (`CORSAIR_CATALOG__GEOMETRY_CACHE_MB`; index/model_cache.py
ByteLRU), keyed by the identity of the model's feature array, held by a weak reference: an entry
goes when the model's arrays do (evicted from the arrays' cache and no request holding them, or a
replaced model: new arrays), and the least recently used go when the budget is spent. A request
holds the scorers and fields it took, so an eviction never pulls one from under it."""

import weakref
from functools import partial

import numpy as np

from index.model_cache import ByteLRU
from service.features.base import Features
from service.geometry.distance import ChamferScorer, DistanceField

DEFAULT_GEOMETRY_MB = 512
# pykdtree's own arrays (point indices and nodes), per point: not visible from Python.
_TREE_BYTES_PER_POINT = 16


class CadGeometry:
    def __init__(
        self, field_cell: float, truncate: float, budget_bytes: int = DEFAULT_GEOMETRY_MB * 2**20
    ):
        """field_cell: the distance fields' grid step; truncate: the distance beyond which a
        point counts as simply unmatched (input units both); budget_bytes: what the cached
        geometry of all models may take."""
        self.field_cell = field_cell
        self.truncate = truncate
        self._scorers = ByteLRU(budget_bytes)

    def resize(self, budget_bytes: int) -> None:
        self._scorers.resize(budget_bytes)

    @property
    def nbytes(self) -> int:
        """The bytes charged for the geometry held now (at most the budget)."""
        return self._scorers.nbytes

    def scorer(self, cad: Features) -> ChamferScorer:
        # Keyed by the feature array, which the scorer does not hold (it holds the points):
        # a value that held its own key would keep it alive, and the entry would never go.
        key = id(cad.local)
        hit = self._scorers.get(key)
        if hit is not None and hit[0]() is cad.local:
            self._scorers.charge(key, _nbytes(hit[1]))  # what it built since (field, ICP grid)
            return hit[1]
        scorer = ChamferScorer(cad.xyz)
        ref = weakref.ref(cad.local, partial(_forget, weakref.ref(self._scorers), key))
        kept = self._scorers.put(key, (ref, scorer), _nbytes(scorer))
        return kept[1] if kept[0]() is cad.local else scorer

    def distance_field(self, cad: Features) -> DistanceField:
        """The model's truncated distance field, cached with its scorer."""
        scorer = self.scorer(cad)
        built = scorer._field is None
        field = scorer.field(self.field_cell, self.truncate)
        if built:
            self._scorers.charge(id(cad.local), _nbytes(scorer))
        return field

    def __len__(self) -> int:
        """How many models' geometry is held."""
        return len(self._scorers)


def _forget(scorers: "weakref.ref[ByteLRU]", key: int, _dead) -> None:
    """The model's feature array is gone: so is its geometry."""
    cache = scorers()
    if cache is not None:
        cache.discard(key)


def _nbytes(scorer: ChamferScorer) -> int:
    """The bytes a scorer holds: its tree's points and nodes, its field, its ICP grid."""
    tree = scorer._tree
    total = tree.xyz.nbytes + _TREE_BYTES_PER_POINT * len(tree.xyz)
    if scorer._field is not None:
        total += scorer._field[1].nbytes
    if scorer._bounded is not None:
        grid = scorer._bounded
        total += sum(a.nbytes for a in (grid.order, grid.starts) if isinstance(a, np.ndarray))
    return total

"""What retrieval and registration look up in each CAD model's geometry: its nearest-point
search (the exact SCD, ICP) and its truncated distance field (the coarse scores of screening,
verification and re-ranking). Computed once per model, cached with it (service/model_cache.py),
and shared: the re-ranking and the engine read the same fields."""

from functools import partial

from service.features.base import Features
from service.geometry.distance import ChamferScorer, DistanceField
from service.model_cache import ModelCache


class CadGeometry:
    def __init__(self, field_cell: float, truncate: float):
        """field_cell: the distance fields' grid step; truncate: the distance beyond which a
        point counts as simply unmatched (input units both)."""
        self.field_cell = field_cell
        self.truncate = truncate
        self._scorers = ModelCache()

    def scorer(self, cad: Features) -> ChamferScorer:
        # Keyed by the feature array, which the scorer does not hold (it holds the points):
        # a value that held its own key would keep it alive, and the entry would never go.
        return self._scorers.get(cad.local, 0, partial(ChamferScorer, cad.xyz))

    def distance_field(self, cad: Features) -> DistanceField:
        """The model's truncated distance field, cached with its scorer."""
        return self.scorer(cad).field(self.field_cell, self.truncate)

    def __len__(self) -> int:
        """How many models' geometry is held."""
        return len(self._scorers)

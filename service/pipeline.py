"""Retrieval and registration, end to end, without the web (the CLI, tests and benchmarks call it
directly). Built once, shared by threads, holds no per-request state."""

import time
from dataclasses import dataclass, field

from index.store import CadIndex, CategoryIndex
from service.errors import IndexMismatch, InvalidRequest, UnknownCategory, UnknownModel
from service.factories import get_engine, get_extractor
from service.features.base import FeatureExtractor, Features
from service.pointcloud import as_points
from service.registration.engine import RegistrationEngine, RegistrationResult
from service.settings import Settings


@dataclass(frozen=True)
class Hit:
    cad_id: str
    distance: float  # L2 distance between global descriptors


@dataclass(frozen=True)
class Retrieval:
    category: str
    hits: tuple[Hit, ...]
    timing_ms: dict[str, float] = field(default_factory=dict)


@dataclass(frozen=True)
class Registration:
    """Pose of CAD model cad_id in the query frame: ``query ≈ R @ cad + p``."""

    category: str
    cad_id: str
    retrieval_distance: float | None  # None when the caller named the model
    result: RegistrationResult
    timing_ms: dict[str, float] = field(default_factory=dict)


class _Timer:
    def __init__(self):
        self.ms: dict[str, float] = {}
        self._start = self._last = time.perf_counter()

    def lap(self, name: str) -> None:
        now = time.perf_counter()
        self.ms[name] = round(1000 * (now - self._last), 3)
        self._last = now

    def done(self) -> dict[str, float]:
        self.ms["total"] = round(1000 * (time.perf_counter() - self._start), 3)
        return self.ms


class Pipeline:
    def __init__(
        self,
        index: CadIndex,
        extractor: FeatureExtractor,
        engine: RegistrationEngine,
        settings: Settings,
    ):
        self.index = index
        self.extractor = extractor
        self.engine = engine
        self.settings = settings
        for cat in index.categories.values():
            check_compatible(cat, extractor)

    def swap_index(self, index: CadIndex) -> None:
        """Serve `index` from now on. Requests in flight keep the snapshot they started with:
        they read `self.index` once, and an index is never modified in place."""
        for cat in index.categories.values():
            check_compatible(cat, self.extractor)
        self.index = index

    @classmethod
    def from_settings(cls, settings: Settings) -> "Pipeline":
        index = CadIndex.load(settings.index_dir)
        return cls(index, get_extractor(settings), get_engine(settings), settings)

    def category(self, name: str) -> CategoryIndex:
        if name not in self.index.categories:
            known = ", ".join(sorted(self.index.categories)) or "none"
            raise UnknownCategory(f"category {name!r} is not in the index; known: {known}")
        return self.index.categories[name]

    def encode(self, points) -> Features:
        """Validated query points -> features at the extractor's resolution."""
        limits = self.settings.limits
        xyz = as_points(points, min_points=limits.min_points, max_points=limits.max_points)
        return self.extractor.extract(xyz)

    def _search(self, cat: CategoryIndex, feats: Features, k: int) -> tuple[Hit, ...]:
        max_k = self.settings.retrieval.max_k
        if not 1 <= k <= max_k:
            raise InvalidRequest(f"k must be between 1 and {max_k}; got {k}")
        return tuple(Hit(i, d) for i, d in cat.search(feats.global_, k))

    def retrieve(self, points, category: str, k: int | None = None) -> Retrieval:
        timer, cat = _Timer(), self.category(category)
        feats = self.encode(points)
        timer.lap("encode")
        hits = self._search(cat, feats, k or self.settings.retrieval.default_k)
        timer.lap("retrieve")
        return Retrieval(category, hits, timer.done())

    def register(
        self,
        points,
        category: str,
        cad_id: str | None = None,
        symmetry_classes: int | None = None,
        seed: int | None = None,
    ) -> Registration:
        timer, cat = _Timer(), self.category(category)
        if cad_id is not None and cad_id not in cat:
            raise UnknownModel(f"cad_id {cad_id!r} is not in category {category!r}")
        g = cat.symmetry_classes if symmetry_classes is None else symmetry_classes
        if not 1 <= g <= 8:
            raise InvalidRequest(f"symmetry_classes must be between 1 and 8; got {g}")
        # Encode the query: local features F^X and global feature g^X.
        query = self.encode(points)
        timer.lap("encode")
        # Retrieve the nearest CAD model in global-feature space, unless the caller named one.
        distance = None
        if cad_id is None:
            top = self._search(cat, query, 1)[0]
            cad_id, distance = top.cad_id, top.distance
        timer.lap("retrieve")
        # Symmetry-aided matching + RANSAC, the pose with the lowest SCD.
        model = cat.get(cad_id)
        cad = Features(model.xyz, model.local, model.global_)
        seed = self.settings.ransac.seed if seed is None else seed
        result = self.engine.register(query, cad, g, seed)
        timer.lap("register")
        return Registration(category, cad_id, distance, result, timer.done())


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

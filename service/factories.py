"""Small factories that build the pipeline's stages from the one config tree.

The stages take plain typed arguments and never see Settings; thresholds in voxel units are
turned into input units here, once.
"""

import math
from collections.abc import Mapping
from pathlib import Path

from index import search_index
from index.search_index import SearchConfig
from service.features.base import FeatureExtractor
from service.registration.engine import RegistrationEngine
from service.registration.params import EngineParams
from service.registration.ransac import RansacParams
from service.settings import Settings


def get_extractor(settings: Settings) -> FeatureExtractor:
    """The default extractor: `features.backend`, for every category features.models omits."""
    f = settings.features
    if f.backend == "classical-fpfh":
        from service.features.classical import ClassicalExtractor

        return ClassicalExtractor(f.voxel_size, f.normal_radius_voxels, f.feature_radius_voxels)
    if f.backend == "learned":
        if f.model_path is None:
            raise ValueError(
                "feature backend 'learned' needs features.model_path "
                "(CORSAIR_FEATURES__MODEL_PATH): an .onnx written by `corsair export`"
            )
        return _learned_extractor(settings, f.model_path)
    raise ValueError(f"unknown feature backend {f.backend!r}; available: classical-fpfh, learned")


class Extractors:
    """The feature extractor of each category: its own learned model when features.models names
    one, else the default. Built once; each extractor is thread-safe and shared."""

    def __init__(
        self, default: FeatureExtractor, by_category: Mapping[str, FeatureExtractor] | None = None
    ):
        self.default = default
        self.by_category = dict(by_category or {})

    def for_category(self, category: str) -> FeatureExtractor:
        return self.by_category.get(category, self.default)


def get_extractors(settings: Settings) -> Extractors:
    """The default extractor and one LearnedExtractor per model file (categories naming the same
    file share it, and its onnxruntime session)."""
    f = settings.features
    default = get_extractor(settings)
    loaded: dict[Path, FeatureExtractor] = {}
    if f.backend == "learned" and f.model_path is not None:
        loaded[f.model_path.resolve()] = default
    by_category = {}
    for category, path in sorted(f.models.items()):
        key = Path(path).resolve()
        if key not in loaded:
            loaded[key] = _learned_extractor(settings, path)
        by_category[category] = loaded[key]
    return Extractors(default, by_category)


def _learned_extractor(settings: Settings, model_path: Path) -> FeatureExtractor:
    from service.features.learned import LearnedExtractor

    f = settings.features
    extractor = LearnedExtractor(
        model_path,
        intra_op_threads=f.onnx_threads,
        request_threads=settings.limits.request_threads,
    )
    # The model fixes the voxel size; the RANSAC and ICP thresholds are in voxels of the settings.
    if not math.isclose(extractor.voxel_size, f.voxel_size):
        raise ValueError(
            f"{model_path} was trained at voxel size {extractor.voxel_size}, but "
            f"features.voxel_size is {f.voxel_size}; set CORSAIR_FEATURES__VOXEL_SIZE="
            f"{extractor.voxel_size}"
        )
    return extractor


def get_engine(settings: Settings) -> RegistrationEngine:
    voxel, m, r = settings.features.voxel_size, settings.matching, settings.ransac
    ransac = RansacParams(
        distance=r.distance_voxels * voxel,
        max_iterations=r.max_iterations,
        confidence=r.confidence,
        edge_similarity=r.edge_similarity,
        guided_tries=r.guided_tries,
        keep=r.keep_hypotheses,
        prescore_size=r.prescore_size,
        rescore_per_batch=r.rescore_per_batch,
    )
    v = settings.verify
    return RegistrationEngine(
        EngineParams(
            k=m.k,
            use_symmetry=m.use_symmetry,
            symmetry_seeds=m.symmetry_seeds,
            symmetry_neighbours=m.symmetry_neighbours,
            ransac=ransac,
            screen_iterations=r.screen_iterations,
            finalists=r.finalists,
            icp_iterations=settings.refine.icp_iterations,
            icp_distance=settings.refine.icp_distance_voxels * voxel,
            verify_poses=v.poses,
            verify_points=v.points,
            verify_icp_iterations=v.icp_iterations,
            field_cell=v.field_cell_voxels * voxel,
            principal_axes=v.principal_axes,
            principal_axes_sweep=v.principal_axes_sweep,
            up_yaws=v.up_yaws,
            other_poses=v.other_poses,
        ),
        threads=settings.limits.request_threads,
    )


def limit_blas_threads(settings: Settings) -> None:
    """Cap numpy's BLAS threads for the whole process at features.blas_threads."""
    from threadpoolctl import threadpool_limits

    threadpool_limits(limits=settings.features.blas_threads, user_api="blas")


def get_search_config(settings: Settings) -> SearchConfig:
    """How categories search their descriptors (catalog.search and its parameters)."""
    c = settings.catalog
    return SearchConfig(
        kind=c.search,
        flat_max=c.flat_max,
        hnsw_m=c.hnsw_m,
        hnsw_ef_construction=c.hnsw_ef_construction,
        hnsw_ef_search=c.hnsw_ef_search,
        ivf_nlist=c.ivf_nlist,
        ivf_nprobe=c.ivf_nprobe,
    )


def configure_search(settings: Settings) -> None:
    """Make get_search_config(settings) the search of every category built from now on
    (process-wide, like the BLAS threads): called before the catalog is loaded."""
    search_index.configure(get_search_config(settings))

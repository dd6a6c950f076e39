"""One config tree: defaults run with no file; every value can be set from CORSAIR_* variables
(nested with "__", e.g. CORSAIR_RANSAC__MAX_ITERATIONS=5000); invalid values fail at start-up."""

import json
from pathlib import Path
from typing import Annotated, Literal
from urllib.parse import urlsplit

from pydantic import (
    BaseModel,
    Field,
    PositiveFloat,
    PositiveInt,
    SecretStr,
    field_validator,
    model_validator,
)
from pydantic_settings import BaseSettings, NoDecode, SettingsConfigDict

# The trained encoders that ship with corsair, one per category (`corsair export` writes them).
# Beside service/ in a checkout and in site-packages alike (the wheel carries them as package data).
ARTIFACTS = Path(__file__).resolve().parents[1] / "model" / "artifacts"


def shipped_models(folder: Path | None = None) -> dict[str, Path]:
    """Category -> folder/<category>.onnx (default folder: ARTIFACTS), for every .onnx with its
    manifest beside it (service/features/learned.py manifest_path); one without is unfinished."""
    folder = ARTIFACTS if folder is None else folder
    if not folder.is_dir():
        return {}
    onnx = sorted(folder.glob("*.onnx"))
    return {p.stem: p for p in onnx if p.with_name(p.stem + ".manifest.json").is_file()}


class FeatureSettings(BaseModel):
    backend: str = "classical-fpfh"
    voxel_size: PositiveFloat = 0.03  # input units; the paper's 0.03 for unit-scale objects
    normal_radius_voxels: PositiveFloat = 2.0
    feature_radius_voxels: PositiveFloat = 5.0
    # backend "learned": the .onnx written by `corsair export` (its manifest sits beside it).
    model_path: Path | None = None
    # Per category, the learned model that serves it (an .onnx of `corsair export`); categories
    # not listed get `backend`. Default: the shipped ones. CORSAIR_FEATURES__MODELS='{}' = none.
    models: dict[str, Path] = Field(default_factory=shipped_models)
    onnx_threads: PositiveInt = 2  # onnxruntime intra-op threads; the target has 2 cores
    # numpy's BLAS (OpenBLAS) threads, for the whole process, set when a Pipeline is built. Its
    # matrices here are small (feature matching, RANSAC's residuals), so a second thread saves
    # 2-3 ms a request, while two requests at once with 2 threads each spin against each other on
    # 2 cores and take twice as long (docs/benchmarks.md).
    blas_threads: PositiveInt = 1


class RetrievalSettings(BaseModel):
    default_k: PositiveInt = 5
    max_k: PositiveInt = 100
    default_top_k: PositiveInt = 3  # /register tries this many retrieved models, keeps the best SCD
    max_top_k: PositiveInt = 10
    max_candidates: PositiveInt = 10_000  # length of a request's `candidates` pool
    # Re-ranking (service/retrieval/rerank.py): this many descriptor neighbours are aligned to
    # the query and ordered by aligned Chamfer distance fused with the descriptor distance;
    # 0 = off.
    rerank_pool: int = Field(20, ge=0, le=100)
    rerank_points: int = Field(256, ge=8)  # subsample of each side in the Chamfer terms
    rerank_descriptor_weight: float = Field(0.5, ge=0.0)


class MatchingSettings(BaseModel):
    k: PositiveInt = Field(5, le=64)  # the paper's nn_K
    use_symmetry: bool = True
    symmetry_seeds: PositiveInt = 32  # Algorithm 1's n
    symmetry_neighbours: PositiveInt = 16
    # G, the number of symmetric parts, per category (number of mirror planes times two).
    symmetry_classes: dict[str, int] = {"chair": 2, "table": 4}
    default_symmetry_classes: int = Field(2, ge=1, le=8)


class RansacSettings(BaseModel):
    distance_voxels: PositiveFloat = 1.5  # inlier threshold
    max_iterations: PositiveInt = 1_000  # per correspondence set that reaches the final round
    screen_iterations: PositiveInt = 250  # every set's budget in the screening round
    finalists: PositiveInt = 3  # sets (over all top_k models) that get the full budget
    confidence: float = Field(0.999, gt=0.0, lt=1.0)
    edge_similarity: float = Field(0.9, gt=0.0, lt=1.0)
    # Draws per sampled edge to find one of the same length on both sides; 0 = uniform triples.
    guided_tries: int = Field(16, ge=0, le=256)
    keep_hypotheses: int = Field(16, ge=0, le=1024)  # distinct runners-up per set, to verify
    prescore_size: PositiveInt = 256  # correspondences that rank each batch's hypotheses first
    rescore_per_batch: PositiveInt = 8  # hypotheses per 1,000 scored on every correspondence
    seed: int = 0  # default seed; a request may pass its own


class VerifySettings(BaseModel):
    """Geometric verification: RANSAC's runners-up scored on the shapes themselves."""

    poses: int = Field(4, ge=0, le=64)  # hypotheses that get the short ICP and the exact SCD
    points: PositiveInt = 256  # query points of the coarse score and the short ICP
    icp_iterations: int = Field(10, ge=0)
    field_cell_voxels: PositiveFloat = 1.0  # distance-field grid step
    # Also verify the 24 poses that align the principal axes (feature-free; not with `up`).
    principal_axes: bool = True
    # > 1: the principal-axes poses also turned about each axis in steps of 90/sweep degrees.
    principal_axes_sweep: int = Field(1, ge=1, le=9)
    # With `up`: this many evenly spaced yaws about it (upright) instead of those; 0 = none.
    up_yaws: int = Field(12, ge=0, le=360)
    # Distinct runner-up poses of the registered model returned beside its best (`other_poses`).
    other_poses: int = Field(2, ge=0, le=8)


class RefineSettings(BaseModel):
    icp_iterations: int = Field(20, ge=0)  # 0 = no ICP polish
    icp_distance_voxels: PositiveFloat = 2.0


class QualitySettings(BaseModel):
    # A pose whose SCD exceeds this many voxels is reported as low_confidence.
    low_confidence_scd_voxels: PositiveFloat = 1.5
    min_inliers: PositiveInt = 12


class LimitSettings(BaseModel):
    min_points: PositiveInt = 32
    max_points: PositiveInt = 500_000
    max_body_bytes: PositiveInt = 64 * 2**20  # larger request bodies get 413
    # nginx's lingering close: after an answer sent before the request body was read (a 413,
    # 401, 503, ...), read and discard the rest of the body for up to linger_s seconds and
    # linger_bytes bytes before closing, so a client that writes its whole body before it reads
    # (urllib) gets the answer instead of a connection reset. 0 = close at once.
    linger_s: float = Field(5.0, ge=0.0)
    linger_bytes: int = Field(128 * 2**20, ge=0)
    max_concurrent: PositiveInt = 2  # CPU-heavy requests running at once (one per core)
    # Threads one request runs its independent pieces on (the encoder's inputs, the feature
    # searches, RANSAC's sets, the verified poses; service/workers.py): its own and helpers
    # shared by all requests, so a request that finds them busy does the work itself. The same
    # answers for any number; 1 = none.
    request_threads: PositiveInt = Field(2, le=64)
    max_queued: int = Field(4, ge=0)  # waiting for a slot; beyond this, 503 with Retry-After
    # A 503 overloaded's Retry-After: the time the requests running and queued need to drain
    # (x the recent median service time / max_concurrent), in whole seconds, at least
    # retry_after_s (also the answer before any request was served), at most retry_after_max_s.
    retry_after_s: PositiveInt = 1
    retry_after_max_s: PositiveInt = 30
    time_budget_ms: PositiveFloat = 5_000  # per /register request; RANSAC stops early past it
    max_batch: PositiveInt = 16  # objects per POST /register/batch


class IdempotencySettings(BaseModel):
    """The answers of POST /models sent with an Idempotency-Key, remembered in the index folder
    (index/idempotency.py): a replay within ttl_s gets the first answer and writes nothing."""

    ttl_s: PositiveFloat = 24 * 3600.0  # seconds a key is remembered from its first use
    max_keys: PositiveInt = 10_000  # beyond this, the oldest keys are forgotten first


class CatalogSettings(BaseModel):
    """Where the CAD catalog is stored (index/stores.py). `url`: a postgresql:// URL (the
    catalog in PostgreSQL, shared by replicas on any host), or a folder path; unset: the index
    folder `index_dir`. Keep a password out of the URL (`corsair config` prints it): libpq reads
    PGPASSWORD or ~/.pgpass.

    `search`: how each category searches its global descriptors (index/search_index.py): "flat"
    (exact), "hnsw" or "ivf" (approximate), or "auto": flat up to `flat_max` models, IVF above
    (docs/benchmarks.md, bench.index_scale). HNSW: `hnsw_m` links per model (memory),
    `hnsw_ef_construction` and `hnsw_ef_search` (recall against time; at least the k asked for
    is used). IVF: `ivf_nlist` lists (0: sqrt of the models it is trained on), `ivf_nprobe`
    searched."""

    url: str | None = None
    # Every model's descriptor stays in memory; its points and local features are read from the
    # store when a request needs them and kept in one LRU of this many MiB per process
    # (index/model_cache.py), and what registration derives from them (KD-tree, distance field,
    # ICP grid) in another of geometry_cache_mb (service/geometry/cad_geometry.py).
    cache_mb: float = Field(1024.0, ge=0.0)
    geometry_cache_mb: float = Field(512.0, ge=0.0)
    search: Literal["auto", "flat", "hnsw", "ivf"] = "auto"
    flat_max: PositiveInt = 30_000
    hnsw_m: int = Field(32, ge=4, le=128)
    hnsw_ef_construction: int = Field(40, ge=8, le=1024)
    hnsw_ef_search: int = Field(64, ge=8, le=4096)
    ivf_nlist: int = Field(0, ge=0)
    ivf_nprobe: PositiveInt = 16


class Settings(BaseSettings):
    model_config = SettingsConfigDict(env_prefix="CORSAIR_", env_nested_delimiter="__")

    index_dir: Path = Path(".cache/demo-index")
    # Poll the index folder's manifest this often and reload on change (0 = never): replicas
    # sharing one folder see each other's writes. Seconds.
    reload_interval_s: float = Field(2.0, ge=0.0)
    # A factory, so the shipped models are looked up when settings are made, not at import.
    features: FeatureSettings = Field(default_factory=FeatureSettings)
    retrieval: RetrievalSettings = RetrievalSettings()
    matching: MatchingSettings = MatchingSettings()
    ransac: RansacSettings = RansacSettings()
    refine: RefineSettings = RefineSettings()
    verify: VerifySettings = VerifySettings()
    quality: QualitySettings = QualitySettings()
    limits: LimitSettings = LimitSettings()
    idempotency: IdempotencySettings = IdempotencySettings()
    catalog: CatalogSettings = CatalogSettings()  # CORSAIR_CATALOG__URL
    # CORSAIR_API_KEY: when set, writes (POST/DELETE /models) need the header X-API-Key.
    api_key: SecretStr | None = None
    # CORSAIR_PROTECT: what else needs the key. "writes": only POST/DELETE /models; "models":
    # every /models operation (reads too); "all": every endpoint but /health and /ready
    # (/retrieve, /register, /register/batch, /models, /version, /docs, /redoc, /openapi.json),
    # and /metrics unless protect_metrics says otherwise. Needs api_key.
    protect: Literal["writes", "models", "all"] = "writes"
    # CORSAIR_PROTECT_READS=true: the older spelling of protect="models" (kept as it was).
    protect_reads: bool = False
    # CORSAIR_PROTECT_METRICS: GET /metrics needs the key; unset: exactly when protect="all".
    # false keeps /metrics open under protect="all", for a scraper that cannot send X-API-Key.
    protect_metrics: bool | None = None
    # CORSAIR_ALLOWED_ORIGINS: web origins (scheme://host[:port]) other than the service's own
    # whose pages may send POST/PUT/PATCH/DELETE, and get CORS headers; "*" = any. A JSON list
    # or comma-separated. Empty: cross-site writes are refused with 403 (CSRF) and no CORS.
    allowed_origins: Annotated[list[str], NoDecode] = []

    @field_validator("allowed_origins", mode="before")
    @classmethod
    def _split_origins(cls, value: object) -> object:
        if isinstance(value, str):
            text = value.strip()
            if text.startswith("["):
                return json.loads(text)
            return [part for part in (p.strip() for p in text.split(",")) if part]
        return value

    @field_validator("allowed_origins")
    @classmethod
    def _normal_origins(cls, origins: list[str]) -> list[str]:
        out = []
        for origin in origins:
            normal = "*" if origin.strip() == "*" else normal_origin(origin)
            if normal is None:
                raise ValueError(f"{origin!r} is not a web origin: use scheme://host[:port]")
            out.append(normal)
        return out

    @model_validator(mode="after")
    def _key_for_protection(self) -> "Settings":
        if self.api_key is None and (self.protect != "writes" or self.protect_metrics):
            raise ValueError(
                "CORSAIR_PROTECT / CORSAIR_PROTECT_METRICS put the key on more endpoints, but "
                "no CORSAIR_API_KEY is set"
            )
        return self

    @property
    def catalog_location(self) -> str:
        """The catalog's store: CORSAIR_CATALOG__URL (a postgresql:// URL or a folder), else
        index_dir."""
        return self.catalog.url or str(self.index_dir)

    def key_required(self, scope: Literal["writes", "models", "all", "metrics"]) -> bool:
        """Whether the endpoints of `scope` need X-API-Key: "writes" (POST/DELETE /models),
        "models" (their reads), "all" (the rest but /health, /ready, /metrics), "metrics"."""
        if self.api_key is None:
            return False
        if scope == "metrics":
            return self.protect == "all" if self.protect_metrics is None else self.protect_metrics
        protect = "models" if self.protect == "writes" and self.protect_reads else self.protect
        levels = ("writes", "models", "all")
        return levels.index(protect) >= levels.index(scope)


def normal_origin(text: str) -> str | None:
    """`text` as a web origin, lowercase and without its scheme's default port
    ("HTTP://Host:80" -> "http://host"), or None when it is not an http(s) scheme://host[:port]
    (a path, a query, user info, "null")."""
    try:
        parts = urlsplit(text.strip())
        port = parts.port
    except ValueError:
        return None
    host = parts.hostname
    if parts.scheme not in ("http", "https") or not host or parts.username is not None:
        return None
    if parts.path not in ("", "/") or parts.query or parts.fragment:
        return None
    if ":" in host:
        host = f"[{host}]"  # IPv6
    default = {"http": 80, "https": 443}[parts.scheme]
    return f"{parts.scheme}://{host}" + (f":{port}" if port not in (None, default) else "")

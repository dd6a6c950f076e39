"""Request and response bodies of the HTTP API (inputs and outputs are separate classes).

Units: CAD models and queries are in the same units (the demo catalog: unit-scale objects,
bounding-box diagonal about 1). Pose convention: ``query ≈ R @ cad_point + p``.
"""

from typing import Any, Literal

from pydantic import BaseModel, Field

from service.api.points import POINTS_DESCRIPTION, Points

EXAMPLE_POINTS = [[0.1, -0.3, 0.2], [0.12, -0.28, 0.2], [0.1, 0.35, -0.22]]
CANDIDATES = Field(
    None,
    description="restrict retrieval to these cad_ids of the category (a per-scene pool)",
    examples=[["demo-chair-0001", "demo-chair-0007"]],
)


def up_field(description: str):
    """The optional gravity-up direction of a request: 3 numbers in the query frame."""
    return Field(
        None, min_length=3, max_length=3, description=description, examples=[[0.0, 0.0, 1.0]]
    )


def scale_field(what: str):
    return Field(
        "fixed",
        description='"fixed": the model at its catalog size (rigid, s = 1); "estimate": the '
        f"model's size in the query is estimated too, within scale_range ({what})",
    )


SCALE_RANGE = Field(
    None,
    min_length=2,
    max_length=2,
    description='with scale "estimate": [lo, hi], the prior on s relative to the catalog model '
    "(0 < lo <= hi <= 16 lo); default [0.5, 2]",
    examples=[[0.5, 2.0]],
)


CATEGORY = Field(
    None,
    description="CAD category to search; omitted: every category is searched and the one whose "
    "3 best models fit the query best (mean aligned Chamfer distance) answers "
    "(`category_choice`)",
    examples=["chair"],
)


class CategoryChoice(BaseModel):
    chamfer: float = Field(
        description="mean aligned Chamfer distance of the chosen category's 3 best models to the "
        "query, query units"
    )
    runner_up: str | None = Field(description="the next-best category; null when only one")
    runner_up_chamfer: float | None = Field(description="the same mean for the runner-up")


def choice_of(choice) -> CategoryChoice | None:
    """The answer's `category_choice` from the pipeline's (service.retrieval.categories)."""
    if choice is None:
        return None
    return CategoryChoice(
        chamfer=choice.chamfer,
        runner_up=choice.runner_up,
        runner_up_chamfer=choice.runner_up_chamfer,
    )


CATEGORY_CHOICE = Field(
    None, description="how the category was chosen when the request named none; else null"
)


class RetrieveRequest(BaseModel):
    category: str | None = CATEGORY
    points: Points = Field(description=POINTS_DESCRIPTION, examples=[EXAMPLE_POINTS])
    k: int | None = Field(None, ge=1, description="how many models to return (default 5)")
    candidates: list[str] | None = CANDIDATES
    up: list[float] | None = up_field(
        "gravity-up direction in the query frame: the re-ranking aligns the models upright "
        "(their +y along `up`) only"
    )
    scale: Literal["fixed", "estimate"] = scale_field("each hit's `scale`")
    scale_range: list[float] | None = SCALE_RANGE


class RetrieveHit(BaseModel):
    cad_id: str = Field(description="id of the CAD model in the index")
    distance: float = Field(description="L2 distance between global shape descriptors")
    chamfer: float | None = Field(
        None,
        description="aligned Chamfer distance to the query (query units), by which the "
        "descriptor's shortlist was re-ranked; null when re-ranking is off",
    )
    scale: float | None = Field(
        None, description='with scale "estimate": the model\'s size s in the query; else null'
    )


class RetrieveResponse(BaseModel):
    category: str = Field(description="the category searched")
    category_choice: CategoryChoice | None = CATEGORY_CHOICE
    results: list[RetrieveHit] = Field(
        description="best first: by aligned Chamfer distance fused with the descriptor distance "
        "(re-ranked), or by descriptor distance"
    )
    warnings: list[str] = Field(description="e.g. a query size implausible for the category")
    timing_ms: dict[str, float] = Field(
        description="encode, retrieve, rerank, total (milliseconds)"
    )


class RegisterRequest(BaseModel):
    category: str | None = Field(
        None,
        description="CAD category to search; omitted: the category of `cad_id`, else every "
        "category is searched and the one whose 3 best models fit the query best (mean aligned "
        "Chamfer distance) is registered (`category_choice`)",
        examples=["chair"],
    )
    points: Points = Field(description=POINTS_DESCRIPTION, examples=[EXAMPLE_POINTS])
    cad_id: str | None = Field(None, description="register this model; default: retrieve")
    top_k: int | None = Field(
        None, ge=1, description="register the top_k retrieved models, keep the lowest SCD"
    )
    candidates: list[str] | None = CANDIDATES
    symmetry_classes: int | None = Field(
        None, ge=1, le=8, description="G of Algorithm 1 (1 = no symmetry); default per model"
    )
    seed: int | None = Field(None, ge=0, description="RANSAC seed; same request + seed, same pose")
    refine: bool = Field(True, description="ICP polish, kept only when it lowers the SCD")
    up: list[float] | None = up_field(
        "gravity-up direction in the query frame: search the yaw about it only (4-DoF), so the "
        "CAD model's +y ends up along `up` and cannot be upside down"
    )
    time_budget_ms: float | None = Field(
        None, gt=0, description="stop RANSAC early past this (capped by the server's limit)"
    )
    scale: Literal["fixed", "estimate"] = scale_field("the answer's `s`")
    scale_range: list[float] | None = SCALE_RANGE


SCALE_S = Field(1.0, description="its s (query ≈ s * R @ cad + p); 1 with scale fixed")


class Alternative(BaseModel):
    cad_id: str = Field(description="another of the top_k retrieved models")
    retrieval_distance: float | None = Field(description="its global-descriptor distance")
    status: Literal["ok", "failed"] = Field(description="whether RANSAC found a pose")
    scd: float | None = Field(description="SCD of its best pose, query units")
    R: list[list[float]] | None = Field(None, description="its pose's rotation; null when failed")
    p: list[float] | None = Field(None, description="its pose's translation; null when failed")
    T: list[list[float]] | None = Field(None, description="4 x 4 [[s R, p], [0, 1]]; null: failed")
    s: float = SCALE_S


class OtherPose(BaseModel):
    R: list[list[float]] = Field(description="3 x 3 rotation (query ≈ R @ cad + p)")
    p: list[float] = Field(description="translation, query units")
    T: list[list[float]] = Field(description="4 x 4 [[s R, p], [0, 1]]")
    s: float = SCALE_S
    scd: float = Field(description="its SCD, query units (not ICP-polished)")


class RegisterResponse(BaseModel):
    category: str = Field(description="the category searched")
    category_choice: CategoryChoice | None = CATEGORY_CHOICE
    cad_id: str = Field(description="the registered CAD model (lowest SCD of the candidates)")
    status: Literal["ok", "low_confidence", "failed"] = Field(
        description="ok; low_confidence: a pose whose SCD or inlier count says it may be wrong; "
        "failed: no pose (R, p, T are null)"
    )
    reason: str = Field(description="why the status is not ok; empty when ok")
    R: list[list[float]] | None = Field(
        description="3 x 3 rotation of the CAD model into the query frame "
        "(query ≈ R @ cad + p; with scale estimate, query ≈ s * R @ cad + p); null when failed"
    )
    p: list[float] | None = Field(description="translation, query units; null when failed")
    T: list[list[float]] | None = Field(
        description="4 x 4 [[s R, p], [0, 1]]: query ≈ T @ [cad, 1]; null when failed"
    )
    s: float = Field(
        1.0,
        description="the CAD model's size in the query: query ≈ s * R @ cad + p (R stays a "
        'rotation); exactly 1 with scale "fixed"',
    )
    scd: float | None = Field(
        description="single-direction Chamfer distance: mean distance from each query point "
        "to its nearest posed CAD point, query units"
    )
    scd_before_refine: float | None = Field(description="the SCD of the RANSAC pose")
    refined: bool = Field(description="the ICP polish was run and lowered the SCD")
    used_symmetry: bool = Field(description="the pose came from part-constrained matching")
    symmetry_classes: int = Field(description="G used (number of symmetric parts)")
    retrieval_distance: float | None = Field(description="null when cad_id was given")
    retrieval_margin: float | None = Field(
        description="second-best minus best retrieval distance (the aligned Chamfer distances "
        "when re-ranked: negative when the descriptor outvoted them); null when cad_id was given"
    )
    n_correspondences: int = Field(description="putative nn_K pairs of the winning set")
    n_inliers: int = Field(description="pairs within the RANSAC threshold of the pose")
    inlier_ratio: float = Field(description="n_inliers / n_correspondences")
    alternatives: list[Alternative] = Field(description="the other top_k models, best SCD first")
    other_poses: list[OtherPose] = Field(
        description="the registered model's next-best poses by SCD, each at least 10 degrees "
        "from the pose and from each other (CORSAIR_VERIFY__OTHER_POSES, default 2): between "
        "different instances the right pose is often one of them, and a robot that can tell "
        "them apart (gravity, other views) can pick it; empty when failed"
    )
    warnings: list[str] = Field(
        description="e.g. a query size implausible for the category, a time budget run out"
    )
    timing_ms: dict[str, float] = Field(
        description="encode, retrieve, rerank, match, ransac, verify, refine, total (milliseconds)"
    )


class RegisterBatchRequest(BaseModel):
    objects: list[RegisterRequest] = Field(description="the objects of one frame", min_length=1)


class RegisterBatchResponse(BaseModel):
    results: list[RegisterResponse] = Field(description="in the order of `objects`")
    timing_ms: dict[str, float] = Field(description="total (milliseconds)")


class ErrorDetail(BaseModel):
    type: str = Field(description="machine-readable error kind, e.g. invalid_point_cloud")
    message: str = Field(description="what is wrong, for a person")
    request_id: str = Field(description="this request's id, also in the X-Request-ID header")


class ErrorBody(BaseModel):
    error: ErrorDetail


# The error answers of the point-taking routes, for their OpenAPI `responses`: 401/403 for the
# key (CORSAIR_PROTECT=all) and 403 cross_site_request too.
POINT_ROUTE_ERRORS: dict[int | str, dict[str, Any]] = {
    code: {"model": ErrorBody} for code in (401, 403, 404, 413, 422)
}


class Health(BaseModel):
    status: Literal["ok"] = Field(description="ok: the index and the extractor are loaded")
    version: str = Field(description="corsair service version")
    extractor: str = Field(
        description="the default feature extractor, of every category without a learned model "
        "of its own (features.models), e.g. classical-fpfh"
    )
    extractors: dict[str, str] = Field(
        description="the feature extractor serving each indexed category",
        examples=[{"chair": "learned-resunet", "table": "classical-fpfh"}],
    )
    categories: dict[str, int] = Field(description="number of CAD models per category")

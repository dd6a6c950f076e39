"""The registration methods compared side by side, behind one call: case in, pose out.

Each is timed around the whole call: ours encodes the query (and retrieves, when the protocol
leaves the model to retrieval) and registers against the indexed features; Open3D computes the
FPFH of both clouds and runs its RANSAC or FGR, then, in the +ICP rows, its point-to-point ICP
with our ICP's budget and reach (the settings' refine.icp_iterations and icp_distance_voxels).
"""

import time
from dataclasses import dataclass

import numpy as np

from bench.baselines.open3d_fpfh import register_open3d
from service.pipeline import Pipeline

METHODS = ("open3d", "open3d-icp", "fgr", "fgr-icp", "nosym", "sym", "sym-icp")
CLASSICAL = ("open3d", "open3d-icp", "fgr", "fgr-icp")  # Open3D's pipelines, no other_poses


@dataclass(frozen=True)
class Pose:
    """``query ≈ rotation @ cad + translation``; NaN when `found` is False."""

    cad_id: str
    found: bool
    rotation: np.ndarray
    translation: np.ndarray
    ms: float
    others: tuple[tuple[np.ndarray, np.ndarray], ...] = ()  # ours: the other_poses (R, p)


@dataclass(frozen=True)
class Ours:
    key: str
    label: str
    pipeline: Pipeline
    refine: bool
    seed: int

    def solve(self, points: np.ndarray, category: str, cad_id: str | None, up=None) -> Pose:
        """Register against cad_id, or against the top-1 retrieved model when it is None;
        with `up` (the gravity direction in the query frame), a yaw-only search about it."""
        start = time.perf_counter()
        reg = self.pipeline.register(
            points, category, cad_id, top_k=1, seed=self.seed, refine=self.refine, up=up
        )
        ms = 1000 * (time.perf_counter() - start)
        r = reg.best.result
        others = tuple((h.rotation, h.translation) for h in r.other_poses)
        return Pose(reg.best.cad_id, r.found, r.rotation, r.translation, ms, others)


@dataclass(frozen=True)
class Open3D:
    """Open3D FPFH + RANSAC or FGR on the raw clouds, ICP-polished when icp_iterations > 0;
    without a cad_id it takes our top-1 retrieval (it has no retrieval of its own), timed
    with it."""

    key: str
    label: str
    pipeline: Pipeline  # for the CAD points, the category scale and the top-1 retrieval
    cad_points: dict[tuple[str, str], np.ndarray]  # (category, cad_id) -> canonical xyz
    max_iterations: int
    seed: int
    solver: str = "ransac"
    icp_iterations: int = 0
    icp_reach_voxels: float = 2.0

    def solve(self, points: np.ndarray, category: str, cad_id: str | None, up=None) -> Pose:
        """`up` is ignored: Open3D's RANSAC searches every rotation."""
        start = time.perf_counter()
        if cad_id is None:
            cad_id = self.pipeline.retrieve(points, category, k=1).hits[0].cad_id
        scale = self.pipeline.category(category).scale
        rot, trans, inliers = register_open3d(
            points,
            self.cad_points[category, cad_id],
            voxel=self.pipeline.extractor_for(category).voxel_size * scale,
            solver=self.solver,
            max_iterations=self.max_iterations,
            icp_iterations=self.icp_iterations,
            icp_reach_voxels=self.icp_reach_voxels,
            seed=self.seed,
        )
        ms = 1000 * (time.perf_counter() - start)
        if inliers < 3:  # Open3D signals "nothing found" with an identity pose
            rot, trans = np.full((3, 3), np.nan), np.full(3, np.nan)
        return Pose(cad_id, inliers >= 3, rot, trans, ms)


def features_label(pipeline: Pipeline, categories: list[str]) -> str:
    """The extractor's name when every category has the same, else each category's:
    "chair learned-resunet, table classical-fpfh"."""
    names = {c: pipeline.extractor_for(c).name for c in sorted(categories)}
    if len(set(names.values())) <= 1:
        return next(iter(names.values()), pipeline.extractors.default.name)
    return ", ".join(f"{c} {n}" for c, n in names.items())


def build_methods(
    keys: tuple[str, ...],
    with_sym: Pipeline,
    without_sym: Pipeline,
    cad_points: dict[tuple[str, str], np.ndarray],
    open3d_iterations: int,
    seed: int,
) -> list:
    """The methods named by keys (a subset of METHODS), in METHODS order, labelled with the
    extractors' names so the report stays true when the extractors change."""
    unknown = sorted(set(keys) - set(METHODS))
    if unknown or not keys:
        raise ValueError(f"unknown methods {unknown}; choose from {', '.join(METHODS)}")
    ours = f"ours ({features_label(with_sym, [c for c, _ in cad_points])})"
    refine = with_sym.settings.refine
    icp = {"icp_iterations": refine.icp_iterations, "icp_reach_voxels": refine.icp_distance_voxels}
    ransac = f"Open3D FPFH + RANSAC {open3d_iterations // 1000}k"

    def open3d(key: str, label: str, **options) -> Open3D:
        return Open3D(key, label, with_sym, cad_points, open3d_iterations, seed, **options)

    table = {
        "open3d": lambda: open3d("open3d", ransac),
        "open3d-icp": lambda: open3d("open3d-icp", f"{ransac} + ICP", **icp),
        "fgr": lambda: open3d("fgr", "Open3D FPFH + FGR", solver="fgr"),
        "fgr-icp": lambda: open3d("fgr-icp", "Open3D FPFH + FGR + ICP", solver="fgr", **icp),
        "nosym": lambda: Ours("nosym", f"{ours} w/o sym", without_sym, False, seed),
        "sym": lambda: Ours("sym", f"{ours} w/ sym", with_sym, False, seed),
        "sym-icp": lambda: Ours("sym-icp", f"{ours} w/ sym + ICP", with_sym, True, seed),
    }
    return [table[k]() for k in METHODS if k in keys]

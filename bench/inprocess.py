"""In process, on the benchmark's pairs: our engine against Open3D's FPFH pipelines (RANSAC,
RANSAC + ICP, FGR + ICP; taking turns on each pair), and the encoder time per object at several
query sizes through the service's feature path (Pipeline.encode)."""

import time
from collections.abc import Callable, Sequence

import numpy as np

from bench.baselines.open3d_fpfh import register_open3d
from bench.latency import by_category, latency_summary, percentile_ms
from bench.pairs import QUERY_SEED, Pair, rotation_error
from model.shapes import generate
from service.geometry.rigid import random_rotation
from service.pipeline import Pipeline

SUCCESS_DEG = 5.0
ENCODE_SIZES = (2_000, 5_000, 20_000)  # query points, encoder time per object
ENCODE_SHAPES = 5  # encoder queries cycle over generate(category, 0..4)


# ------------------------------------------------------------------------------------------------
# Our engine and the Open3D baseline on the same pairs
# ------------------------------------------------------------------------------------------------


def time_methods(
    solvers: dict[str, Callable[[Pair], np.ndarray]], pairs: list[Pair], repeats: int
) -> dict[str, dict]:
    """Per method, the median wall ms of solve(pair) -> R (3, 3) over pairs x repeats (overall
    and per category), and the accuracy of the first repeat: fraction with RRE <= SUCCESS_DEG,
    median RRE in degrees. The methods take turns on each pair (the first one alternating), so
    a machine whose speed drifts during the run slows them alike and their ratio holds."""
    names = list(solvers)
    for name in names:  # warm-up, not timed: first-call imports and allocations
        solvers[name](pairs[0])
    times: dict[str, list[float]] = {name: [] for name in names}
    errors: dict[str, list[float]] = {name: [] for name in names}
    categories = []
    for rep in range(repeats):
        for i, pair in enumerate(pairs):
            categories.append(pair.category)
            shift = (rep + i) % len(names)
            for name in names[shift:] + names[:shift]:
                start = time.perf_counter()
                rot = solvers[name](pair)
                times[name].append(1000 * (time.perf_counter() - start))
                if rep == 0:
                    errors[name].append(rotation_error(pair, rot))
    return {
        name: {
            "median_ms": percentile_ms(times[name], 50),
            "median_ms_by_category": by_category(times[name], categories),
            "success_rate": round(float(np.mean(np.array(errors[name]) <= SUCCESS_DEG)), 3),
            "median_rre_deg": round(float(np.median(errors[name])), 2),
        }
        for name in names
    }


# Open3D's pipelines of the comparison, (solver, ICP polish): the tutorial's RANSAC, and RANSAC
# or FGR polished by point-to-point ICP with our ICP's budget and reach (the refine settings).
PEERS = {"open3d": ("ransac", False), "open3d-icp": ("ransac", True), "fgr-icp": ("fgr", True)}


def compare_in_process(pipeline: Pipeline, pairs: list[Pair], repeats: int) -> dict[str, dict]:
    """Our pipeline (query encoding + symmetry-aided registration against the indexed model) and
    Open3D's (FPFH of both clouds + RANSAC or FGR, + ICP), each told which CAD model to
    register, taking turns on each pair."""
    refine = pipeline.settings.refine

    def ours(pair: Pair) -> np.ndarray:
        return pipeline.register(pair.query, pair.category, cad_id=pair.cad_id).best.result.rotation

    def peer(solver: str, icp: bool) -> Callable[[Pair], np.ndarray]:
        iterations = refine.icp_iterations if icp else 0
        reach = refine.icp_distance_voxels

        def solve(pair: Pair) -> np.ndarray:
            return register_open3d(
                pair.query, pair.cad, solver=solver, icp_iterations=iterations,
                icp_reach_voxels=reach, seed=0,
            )[0]  # fmt: skip

        return solve

    solvers = {"corsair": ours, **{name: peer(*how) for name, how in PEERS.items()}}
    return time_methods(solvers, pairs, repeats)


# ------------------------------------------------------------------------------------------------
# Encoder time per object, through the service's feature path
# ------------------------------------------------------------------------------------------------


def extractor_name(extractor) -> dict:
    """What identifies the extractor that serves a category (a subset of its describe())."""
    keys = ("name", "version", "voxel_size", "architecture", "global_feature", "trained")
    return {k: v for k, v in extractor.describe().items() if k in keys}


def encoder_queries(category: str, n_points: int, count: int) -> list[np.ndarray]:
    """count queries of n_points, generate(category, i % ENCODE_SHAPES) under random poses."""
    queries = []
    for j in range(count):
        rng = np.random.default_rng([QUERY_SEED, n_points, j])
        rot, trans = random_rotation(rng), rng.uniform(-0.5, 0.5, size=3)
        shape = generate(category, j % ENCODE_SHAPES)
        queries.append(shape.sample(n_points, seed=QUERY_SEED + j) @ rot.T + trans)
    return [q.astype(np.float32) for q in queries]


def time_encoder(
    pipeline: Pipeline, categories: Sequence[str], sizes: Sequence[int], repeats: int
) -> dict[str, dict]:
    """Per category, the extractor serving it (Pipeline.extractor_for: its learned model when
    one is shipped, else the default) and, per query size, the median and p90 ms of
    pipeline.encode(points, category, scale): validation, scaling, voxelising, features. One
    untimed warm-up per category and size; `median_voxels`: points the features describe."""
    out = {}
    for category in categories:
        scale = pipeline.category(category).scale
        rows = []
        for n in sizes:
            queries = encoder_queries(category, n, repeats)
            pipeline.encode(queries[0], category, scale)  # warm-up: first-call allocations
            times, voxels = [], []
            for q in queries:
                start = time.perf_counter()
                feats = pipeline.encode(q, category, scale)
                times.append(1000 * (time.perf_counter() - start))
                voxels.append(len(feats.xyz))
            lat = latency_summary(times)
            rows.append(
                {
                    "points": n,
                    "n": lat["n"],
                    "median_ms": lat["median_ms"],
                    "p90_ms": lat["p90_ms"],
                    "median_voxels": int(np.median(voxels)),
                }
            )
        out[category] = {
            "extractor": extractor_name(pipeline.extractor_for(category)),
            "sizes": rows,
        }
    return out

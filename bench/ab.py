"""Two versions of corsair side by side in one process: how much faster (or slower) a change
makes each stage of a registration, on a machine whose speed drifts.

    python -m bench.ab --base REF [--index .cache/demo-index] [--top-k 0] [--passes 6] [--up]

On a shared machine the same code runs 1.5x faster or slower from one minute to the next, so
two runs of `make bench` cannot tell a 10% change from the noise. Here the working tree and the
git revision REF (checked out into a temporary worktree) are both imported, each with its own
modules, and register every demo pair in turn (which one goes first alternates), so both see the
same machine. What is compared is the median, per category and stage, of the ratio new / base
on the same pair: the drift cancels in each ratio. Both use the same index, settings and seed;
the answers are compared too (the largest difference of R and p between the two). With --up
the queries are posed upright (turned about y only) and both register them with gravity known
(up = +y): the 4-DoF path.

OpenMP runs one thread (OMP_NUM_THREADS=1, unless set): two versions' OpenMP runtimes in one
process (FAISS's, pykdtree's) would otherwise wait for each other's spinning threads, which a
service running one version does not do.
"""

from __future__ import annotations

import argparse
import importlib
import os
import subprocess
import sys
import tempfile
import time
from collections import defaultdict
from dataclasses import replace
from pathlib import Path

import numpy as np

from service.malloc import keep_freed_memory

REPO = Path(__file__).resolve().parent.parent
OURS = ("service", "model", "index", "bench")  # the packages that a version brings with it
# Where a version keeps its benchmark pairs and the eval's warm-up: bench/ from 0.2.0, service/
# before it (so that a 0.1.0 revision can still be the base).
LAYOUTS = (
    ("bench.pairs", "bench.eval.database"),
    ("service.bench", "service.eval.runner"),
)


def load_pipeline(tree: Path, index: Path):
    """A Pipeline, and make_pairs, of the source tree at `tree`, on modules of its own: ours are
    dropped from sys.modules first, so that the tree's files are imported afresh, and the
    objects keep their modules after the next tree is loaded."""
    for name in [m for m in sys.modules if m.split(".")[0] in OURS]:
        del sys.modules[name]
    sys.path.insert(0, str(tree))
    try:
        pipeline = importlib.import_module("service.pipeline")
        settings = importlib.import_module("service.settings")
        bench, runner = _measuring_modules(tree)
        pipe = pipeline.Pipeline.from_settings(settings.Settings(index_dir=index))
        runner.warm_cad_splits(pipe)  # each model's split and fields, before the timing
    finally:
        sys.path.remove(str(tree))
    return pipe, bench.make_pairs


def _measuring_modules(tree: Path):
    """The tree's benchmark module (make_pairs) and eval runner (warm_cad_splits), from its own
    files: the first layout of LAYOUTS whose files the tree has."""
    for bench_name, runner_name in LAYOUTS:
        if (tree / (bench_name.replace(".", "/") + ".py")).is_file():
            return importlib.import_module(bench_name), importlib.import_module(runner_name)
    raise SystemExit(f"{tree} has none of the benchmark modules {[b for b, _ in LAYOUTS]}")


UP = np.array([0.0, 1.0, 0.0])  # the demo models' up, and the upright queries' (--up)


def upright(pairs: list) -> list:
    """The pairs with each query turned about y only (a yaw drawn per pair from its own
    generator) instead of its random rotation, so that up = +y in the query frame (--up)."""
    out = []
    for j, pair in enumerate(pairs):
        yaw = np.random.default_rng([20_000, j]).uniform(0.0, 2.0 * np.pi)
        c, s = np.cos(yaw), np.sin(yaw)
        rot = np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])
        in_cad = (pair.query.astype(np.float64) - pair.trans) @ pair.rot  # R^T (x - p)
        query = (in_cad @ rot.T + pair.trans).astype(np.float32)
        out.append(replace(pair, query=query, rot=rot))
    return out


def compare(base, new, pairs, top_k: int, passes: int, up=None) -> dict:
    """Per (category, stage): the base's and the new median ms and the median paired ratio; the
    largest difference between the two versions' poses of one model, and how many answers
    picked another model. top_k 0: the model is named; up: gravity given to both."""
    times: dict[tuple[str, str, str], list[float]] = defaultdict(list)
    largest, other_model = 0.0, 0
    for rep in range(passes + 1):  # the first pass warms up, untimed
        for i, pair in enumerate(pairs):
            cad_id = pair.cad_id if top_k == 0 else None
            sides = [("base", base), ("new", new)]
            answers = {}
            for side, pipe in sides if (rep + i) % 2 == 0 else sides[::-1]:
                start = time.perf_counter()
                out = pipe.register(
                    pair.query, pair.category, cad_id, top_k=top_k or None, seed=0, up=up
                )
                wall = 1000 * (time.perf_counter() - start)
                result = out.best.result
                answers[side] = (
                    out.best.cad_id,
                    np.r_[result.rotation.ravel(), result.translation],
                )
                if rep:
                    for stage, ms in [*out.timing_ms.items(), ("wall", wall)]:
                        times[pair.category, stage, side].append(ms)
            (base_id, base_pose), (new_id, new_pose) = answers["base"], answers["new"]
            if base_id != new_id:
                other_model += 1
            else:
                largest = max(largest, float(np.nanmax(np.abs(base_pose - new_pose))))
    rows = []
    for category, stage in sorted({(c, s) for c, s, _ in times}):
        b, n = np.array(times[category, stage, "base"]), np.array(times[category, stage, "new"])
        if len(b) != len(n) or np.median(b) < 0.05:  # a stage that takes no time (retrieve)
            continue
        ratio = float(np.median(n / np.maximum(b, 1e-9)))
        rows.append((category, stage, float(np.median(b)), float(np.median(n)), ratio))
    return {"rows": rows, "largest_pose_difference": largest, "other_model": other_model}


def markdown(
    report: dict, base_ref: str, top_k: int, passes: int, n_pairs: int, up: bool = False
) -> str:
    mode = "the model named (cad_id)" if top_k == 0 else f"top_k={top_k}"
    if up:
        mode += ", upright queries with up = +y given"
    lines = [
        f"{n_pairs} demo pairs, {mode}, {passes} passes, each pair registered by both in turn; "
        f"base = {base_ref}, new = the working tree; OMP_NUM_THREADS="
        f"{os.environ.get('OMP_NUM_THREADS')}",
        "",
        "| category | stage | base ms | new ms | new / base (median of paired ratios) |",
        "|---|---|---:|---:|---:|",
    ]
    for category, stage, b, n, ratio in report["rows"]:
        lines.append(f"| {category} | {stage} | {b:.1f} | {n:.1f} | {ratio:.2f} |")
    lines += [
        "",
        "Largest difference between the two versions' answers (entries of R and p): "
        f"{report['largest_pose_difference']:.2g}; answers with another model: "
        f"{report['other_model']} of {n_pairs * (passes + 1)}",
    ]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(prog="python -m bench.ab", description=__doc__)
    parser.add_argument("--base", required=True, help="git revision to compare against")
    parser.add_argument("--index", type=Path, default=REPO / ".cache" / "demo-index")
    parser.add_argument("--pairs", type=int, default=10, help="demo pairs, chairs and tables")
    parser.add_argument("--top-k", type=int, default=0, help="0: name the model (cad_id)")
    parser.add_argument("--passes", type=int, default=6, help="timed passes over the pairs")
    parser.add_argument(
        "--up", action="store_true", help="upright queries, registered with up = +y (4-DoF)"
    )
    args = parser.parse_args(argv)
    # Before the first pipeline loads an OpenMP runtime (none is loaded yet by `python -m`).
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    keep_freed_memory()  # as the service does, for both versions (it is the process's)
    if args.pairs < 1 or args.passes < 1 or args.top_k < 0:
        parser.error("--pairs and --passes must be >= 1, --top-k >= 0")
    if not (args.index / "manifest.json").is_file():
        parser.error(f"no index at {args.index} (make demo-index builds the demo one)")
    index = args.index.resolve()
    with tempfile.TemporaryDirectory(prefix="corsair-ab-") as tmp:
        tree = Path(tmp) / "base"
        git = ["git", "-C", str(REPO)]
        subprocess.run(
            [*git, "worktree", "add", "--detach", "-q", str(tree), args.base], check=True
        )
        try:
            base, _ = load_pipeline(tree, index)
            new, make_pairs = load_pipeline(REPO, index)
            pairs = make_pairs(args.pairs, 5000)
            if args.up:
                pairs = upright(pairs)
            up = UP if args.up else None
            report = compare(base, new, pairs, args.top_k, args.passes, up)
        finally:
            subprocess.run([*git, "worktree", "remove", "--force", str(tree)], check=False)
    print(markdown(report, args.base, args.top_k, args.passes, args.pairs, args.up))


if __name__ == "__main__":
    main()

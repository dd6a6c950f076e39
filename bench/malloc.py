"""Freed memory kept or handed back (service/malloc.py), side by side in one process: the page
faults and the time of each registration under glibc's starting thresholds and under ours.

    python -m bench.malloc [--index .cache/demo-index] [--top-k 3] [--passes 6]

glibc's own thresholds move (they rise as large blocks are freed), and once set they cannot be
given back to glibc's adjustment. So the "default" side here is glibc's starting point, 128 KiB
for both thresholds. A fresh process left to glibc's adjustment faults less than that, but not
nothing: `ru_minflt` around each request of a plain process says how much. The two settings
alternate by pass (which one goes first alternates too). The report is per category: each side's
median time and page faults, and the median over the pairs of the ratio kept / default, in
which the machine's drift cancels. Linux with glibc only.
"""

from __future__ import annotations

import argparse
import platform
import resource
import sys
import time
from pathlib import Path

import numpy as np

from bench.pairs import Pair, check_catalog, make_pairs
from service import malloc
from service.pipeline import Pipeline
from service.settings import Settings

REPO = Path(__file__).resolve().parent.parent
GLIBC_START = 128 * 1024  # glibc's initial mmap and trim thresholds (malloc.h)


def set_thresholds(kept: bool) -> None:
    """Ours (service/malloc.py) or glibc's starting ones; the freed top of the heap goes back
    to the kernel on the switch to glibc's, as it would have."""
    if kept:
        malloc.keep_freed_memory()
    else:
        malloc.set_thresholds(GLIBC_START, GLIBC_START, trim_now=True)


def _register(pipeline: Pipeline, pair: Pair, top_k: int) -> tuple[float, int]:
    """Wall ms and minor page faults of one registration (top_k 0: the model named)."""
    before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
    start = time.perf_counter()
    if top_k:
        pipeline.register(pair.query, pair.category, None, top_k=top_k, seed=0)
    else:
        pipeline.register(pair.query, pair.category, pair.cad_id, seed=0)
    ms = 1000 * (time.perf_counter() - start)
    return ms, resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before


def compare(pipeline: Pipeline, pairs: list[Pair], top_k: int, passes: int) -> dict:
    """Every pair registered under both settings in each pass, after one untimed pass of each;
    the process keeps ours at the end."""
    runs: dict[tuple[bool, int], list[tuple[float, int]]] = {}
    for n in range(passes + 1):
        for kept in (True, False) if n % 2 else (False, True):
            set_thresholds(kept)
            for i, pair in enumerate(pairs):
                result = _register(pipeline, pair, top_k)
                if n:  # the first pass of each is a warm-up
                    runs.setdefault((kept, i), []).append(result)
    set_thresholds(True)
    rows = []
    for category in sorted({p.category for p in pairs}):
        ids = [i for i, p in enumerate(pairs) if p.category == category]

        def median(kept: bool, column: int, ids=ids) -> float:
            return float(np.median([r[column] for i in ids for r in runs[kept, i]]))

        ratio = np.median(
            [
                np.median([r[0] for r in runs[True, i]]) / np.median([r[0] for r in runs[False, i]])
                for i in ids
            ]
        )
        rows.append(
            (category, median(False, 0), median(False, 1), median(True, 0), median(True, 1),
             float(ratio))
        )  # fmt: skip
    return {"rows": rows, "top_k": top_k, "passes": passes, "pairs": len(pairs)}


def markdown(report: dict) -> str:
    setting = f"top_k={report['top_k']}" if report["top_k"] else "the model named (cad_id)"
    lines = [
        f"{report['pairs']} demo pairs, {setting}, {report['passes']} passes, the two settings "
        "alternating by pass in one process",
        "",
        "| category | glibc's start: ms | page faults | kept (service/malloc.py): ms | "
        "page faults | kept / start (median of paired ratios) |",
        "|---|---:|---:|---:|---:|---:|",
    ]
    for category, ms0, f0, ms1, f1, ratio in report["rows"]:
        lines.append(f"| {category} | {ms0:.1f} | {f0:.0f} | {ms1:.1f} | {f1:.0f} | {ratio:.2f} |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(prog="python -m bench.malloc", description=__doc__)
    parser.add_argument("--index", type=Path, default=REPO / ".cache" / "demo-index")
    parser.add_argument("--pairs", type=int, default=10, help="demo pairs, chairs and tables")
    parser.add_argument("--top-k", type=int, default=3, help="0: name the model (cad_id)")
    parser.add_argument("--passes", type=int, default=6, help="timed passes of each setting")
    args = parser.parse_args(argv)
    if not sys.platform.startswith("linux") or platform.libc_ver()[0] != "glibc":
        parser.error("the thresholds compared are glibc's: Linux with glibc only")
    if args.pairs < 1 or args.passes < 1 or args.top_k < 0:
        parser.error("--pairs and --passes must be >= 1, --top-k >= 0")
    if not (args.index / "manifest.json").is_file():
        parser.error(f"no index at {args.index} (make demo-index builds the demo one)")
    pipeline = Pipeline.from_settings(Settings(index_dir=args.index))
    pairs = make_pairs(args.pairs, 5000)
    check_catalog(pipeline, pairs)
    print(markdown(compare(pipeline, pairs, args.top_k, args.passes)))


if __name__ == "__main__":
    main()

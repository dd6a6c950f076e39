"""A short benchmark for the README: HTTP latency of a real `corsair serve` (sequential, and
under a bounded load of concurrent clients), our registration engine against the Open3D FPFH +
RANSAC baseline on the same query pairs, the encoder time per object at several query sizes, and
the resident memory of the service per 1,000 indexed CAD models.

    python -m bench.run --index .cache/demo-index --pairs 10 --repeats 3 --json bench.json

Queries come from the demo catalog's generated shapes (model `demo-<category>-<i:04d>` is
`model.shapes.generate(category, i)`), resampled and put under a random rigid pose. All times are
wall-clock milliseconds; rotation errors are degrees, up to the shape's symmetries. Memory is the
RSS of a fresh `corsair serve` subprocess after /ready, on indexes of synthetic copies of the
catalog's own models (same array sizes), at several catalog sizes; reported as the slope.
"""

import argparse
import json
import logging
from dataclasses import dataclass
from pathlib import Path

from bench.http_timing import LOAD_CLIENTS, LOAD_REQUESTS, time_http, time_load
from bench.inprocess import ENCODE_SIZES, compare_in_process, time_encoder
from bench.memory import MEMORY_MODELS, measure_memory, measure_prepared
from bench.pairs import check_catalog, make_pairs
from bench.report import machine, markdown
from bench.server import served
from service.malloc import keep_freed_memory
from service.pipeline import Pipeline
from service.settings import Settings

log = logging.getLogger("corsair.bench")


@dataclass(frozen=True)
class Options:
    """The sizes of the measurements beyond the pairs (main's defaults are the module's)."""

    encode_sizes: tuple[int, ...] = ENCODE_SIZES
    encode_repeats: int = 10
    load_clients: tuple[int, ...] = LOAD_CLIENTS
    load_requests: int = LOAD_REQUESTS
    memory_models: tuple[int, ...] = MEMORY_MODELS


def run(
    index: Path, n_pairs: int, repeats: int, n_points: int, options: Options | None = None
) -> dict:
    """Every measurement of the benchmark, as a JSON-ready dict. One after the other, never
    overlapping: HTTP (sequential, then under load), in process, encoder, memory."""
    opts = options or Options()
    the_machine = machine()
    pairs = make_pairs(n_pairs, n_points)
    settings = Settings(index_dir=index)
    pipeline = Pipeline.from_settings(settings)
    check_catalog(pipeline, pairs)
    with served(index) as url:
        http, hits = time_http(url, pairs, repeats)
        load = time_load(url, pairs, opts.load_clients, opts.load_requests)
    in_process = compare_in_process(pipeline, pairs, repeats)
    # Against the strongest peer: Open3D's tutorial pipeline, RANSAC + ICP.
    ratio = in_process["corsair"]["median_ms"] / in_process["open3d-icp"]["median_ms"]
    categories = sorted(dict.fromkeys(p.category for p in pairs))
    encoder = time_encoder(pipeline, categories, opts.encode_sizes, opts.encode_repeats)
    memory = measure_memory(index, opts.memory_models)
    prepared = measure_prepared(pipeline)
    limits = settings.limits
    return {
        "machine": the_machine,
        "config": {
            "pairs": n_pairs,
            "repeats": repeats,
            "points": n_points,
            "index": str(index),
            "encode_sizes": list(opts.encode_sizes),
            "encode_repeats": opts.encode_repeats,
            "load_clients": list(opts.load_clients),
            "load_requests_per_client": opts.load_requests,
            "memory_models": list(opts.memory_models),
            "limits": {"max_concurrent": limits.max_concurrent, "max_queued": limits.max_queued},
        },
        "http": http,
        "retrieval": hits,
        "in_process": in_process,
        "ratio_ours_over_open3d": round(ratio, 3),
        "load": load,
        "encoder": encoder,
        "memory": memory,
        "prepared": prepared,
    }


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(prog="python -m bench.run", description=__doc__)
    parser.add_argument("--index", type=Path, required=True, help="index folder (the demo)")
    parser.add_argument("--pairs", type=int, default=10, help="query pairs, half chairs")
    parser.add_argument("--repeats", type=int, default=3, help="timed passes over the pairs")
    parser.add_argument("--points", type=int, default=5000, help="points per query")
    parser.add_argument("--json", type=Path, help="also write the numbers here")
    parser.add_argument(
        "--encode-sizes",
        type=int,
        nargs="+",
        default=list(ENCODE_SIZES),
        metavar="N",
        help="query sizes (points) of the encoder timing",
    )
    parser.add_argument(
        "--encode-repeats", type=int, default=10, help="timed encodings per category and size"
    )
    parser.add_argument(
        "--load-clients",
        type=int,
        nargs="+",
        default=list(LOAD_CLIENTS),
        metavar="C",
        help="concurrent clients of each bounded-load run",
    )
    parser.add_argument(
        "--load-requests",
        type=int,
        default=LOAD_REQUESTS,
        help="requests per client, endpoint and load run",
    )
    parser.add_argument(
        "--memory-models",
        type=int,
        nargs="+",
        default=list(MEMORY_MODELS),
        metavar="N",
        help="catalog sizes of the memory slope (two or more)",
    )
    args = parser.parse_args(argv)
    if args.pairs < 1 or args.repeats < 1:
        parser.error("--pairs and --repeats must be at least 1")
    if args.encode_repeats < 1 or args.load_requests < 1:
        parser.error("--encode-repeats and --load-requests must be at least 1")
    if min(args.encode_sizes) < 1 or min(args.load_clients) < 1:
        parser.error("--encode-sizes and --load-clients must be at least 1")
    if min(args.memory_models) < 0 or len(set(args.memory_models)) < 2:
        parser.error("--memory-models needs two or more distinct sizes, none negative")
    options = Options(
        tuple(args.encode_sizes), args.encode_repeats, tuple(args.load_clients),
        args.load_requests, tuple(args.memory_models),
    )  # fmt: skip
    logging.basicConfig(level="INFO", format="%(message)s")
    logging.getLogger("httpx").setLevel(logging.WARNING)  # one INFO line per request otherwise
    log.info("benchmarking %d pairs x %d repeats on %s ...", args.pairs, args.repeats, args.index)
    keep_freed_memory()  # the in-process timings, as the service runs (service/malloc.py)
    report = run(args.index, args.pairs, args.repeats, args.points, options)
    print(markdown(report))
    if args.json:
        args.json.write_text(json.dumps(report, indent=2) + "\n")
        log.info("wrote %s", args.json)


if __name__ == "__main__":
    main()

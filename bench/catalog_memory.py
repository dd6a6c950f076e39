"""Resident memory of a process serving a catalog whose models' arrays are read on demand
(index/model_cache.py), against the catalog's size and the cache's budget, on either store.

    python -m bench.catalog_memory [--store folder] [--index .cache/demo-index]
        [--models 0 5000 10000] [--cache-mb 64 1024]
    python -m bench.catalog_memory --store postgres [--models 1000 10000 100000] [--cache-mb 64]
        [--voxels 64] [--url postgresql://.../<database to recreate>]

Folder store: for each size, an index of synthetic copies of the template's models (bench/memory.py
synthetic_index). PostgreSQL: for each size, a database seeded by COPY with that many synthetic
chairs in one category (bench/catalog_writes.py seed_postgres: copies of one generated chair
encoded by the shipped chair extractor, cut to `--voxels` voxels, with random global
descriptors); without --url, on a throwaway PostgreSQL (bench/pgserver.py).

For each budget, a fresh process loads the catalog (Pipeline.from_settings, which sets the
cache's budget as CORSAIR_CATALOG__CACHE_MB does), reads VmRSS, registers 10 queries (top_k=3: 20
models re-ranked each; folder: the catalog's own models, PostgreSQL: 5,000-point generated chairs
of other seeds), then reads the arrays of every model once (a long-lived process that has served
each model), and reads VmRSS again. One JSON line per row, RSS in MiB.
"""

import argparse
import json
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

from bench.catalog_writes import exit_on_sigterm
from bench.memory import synthetic_index

CHILD = r"""
import json, os, sys, numpy as np
from bench.memory import process_memory_kib
from index.model_cache import ARRAYS
from service.pipeline import Pipeline
from service.settings import Settings
config = json.loads(sys.argv[1])
pipe = Pipeline.from_settings(Settings(**config["settings"]))
pid = os.getpid()
rows = {"loaded": process_memory_kib(pid)["rss_kib"]}
cats = pipe.index.categories
if cats:
    if config["queries"] == "generated":
        from bench.catalog_writes import upload_clouds
        queries = [(cloud, "chair") for cloud in upload_clouds(10)]
    else:
        queries = []
        for i in range(10):
            cat = cats[sorted(cats)[i % len(cats)]]
            m = cat.get(cat.cad_ids[(i * 7919) % len(cat)])
            queries.append((m.xyz * np.float32(cat.scale), cat.category))
    for points, category in queries:
        pipe.register(points, category, top_k=3, seed=0)
    rows["served_10"] = process_memory_kib(pid)["rss_kib"]
    rows["reads_10"] = ARRAYS.misses
    for cat in cats.values():
        for cad_id in cat.cad_ids:
            cat.get(cad_id).arrays()
    rows["read_all"] = process_memory_kib(pid)["rss_kib"]
rows["cache_mib"] = ARRAYS.nbytes / 2**20
rows["geometry_mib"] = pipe.engine.geometry.nbytes / 2**20
print(json.dumps(rows))
"""


def measure(settings: dict, queries: str) -> dict:
    """One fresh process on the catalog of `settings` (Settings keyword arguments): its RSS in
    MiB loaded, after 10 registrations and after reading every model, its caches' MiB, and how
    many models' arrays the registrations read from the store."""
    config = json.dumps({"settings": settings, "queries": queries})
    out = subprocess.run([sys.executable, "-c", CHILD, config], check=True,
                         capture_output=True, text=True)  # fmt: skip
    r = json.loads(out.stdout.strip().splitlines()[-1])
    row = {k: round(r[k] / 1024, 1) for k in ("loaded", "served_10", "read_all") if k in r}
    out = {"rss_mib": row, "arrays_cached_mib": round(r["cache_mib"], 2),
           "geometry_cached_mib": round(r["geometry_mib"], 2)}  # fmt: skip
    if "reads_10" in r:  # models whose arrays the 10 registrations read from the store
        out["array_reads_10_requests"] = r["reads_10"]
    return out


def folder_rows(template: Path, sizes: list[int], budgets: list[float]):
    with tempfile.TemporaryDirectory(prefix="corsair-catalog-memory-") as tmp:
        for n in sizes:
            folder = Path(tmp) / f"n{n}"
            synthetic_index(template, folder, n)
            for mb in budgets:
                settings = {"index_dir": str(folder), "catalog": {"cache_mb": mb}}
                yield {"store": "folder", "models": n, "cache_mb": mb,
                       **measure(settings, "catalog")}  # fmt: skip
            shutil.rmtree(folder)


def postgres_rows(url: str | None, sizes: list[int], budgets: list[float], voxels: int):
    from bench.catalog_writes import (
        Copies,
        local_postgres,
        recreate_database,
        seed_postgres,
        template,
    )

    base = template()
    per_model = Copies(base, voxels)
    model_kib = (per_model.xyz.nbytes + per_model.local.nbytes) / 1024
    with local_postgres(url) as db:
        for n in sizes:
            recreate_database(db)
            seed_postgres(db, base, n, voxels)
            for mb in budgets:
                settings = {"catalog": {"url": db, "cache_mb": mb}}
                yield {"store": "postgres", "models": n, "cache_mb": mb,
                       "seeded_voxels": len(per_model.xyz), "arrays_kib_per_model":
                       round(model_kib, 1), **measure(settings, "generated")}  # fmt: skip


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(prog="python -m bench.catalog_memory", description=__doc__)
    parser.add_argument("--store", choices=("folder", "postgres"), default="folder")
    parser.add_argument("--index", type=Path, default=Path(".cache/demo-index"),
                        help="folder store: the index whose models are copied")  # fmt: skip
    parser.add_argument("--url", help="PostgreSQL: postgresql://.../<database to recreate>; "
                        "default: a throwaway server")  # fmt: skip
    parser.add_argument("--models", type=int, nargs="+")
    parser.add_argument("--cache-mb", type=float, nargs="+")
    parser.add_argument("--voxels", type=int, default=64,
                        help="PostgreSQL: voxels per seeded copy (0: all)")  # fmt: skip
    args = parser.parse_args(argv)
    exit_on_sigterm()
    if args.store == "folder":
        rows = folder_rows(args.index, args.models or [0, 5000, 10000], args.cache_mb or [64, 1024])
    else:
        sizes, budgets = args.models or [1000, 10000, 100000], args.cache_mb or [64]
        rows = postgres_rows(args.url, sizes, budgets, args.voxels)
    for row in rows:
        print(json.dumps(row), flush=True)


if __name__ == "__main__":
    main()

"""Resident memory of a process serving a catalog whose models' arrays are read on demand
(index/model_cache.py), against the catalog's size and the cache's budget.

    python -m bench.catalog_memory [--index .cache/demo-index] [--models 0 5000 10000]
        [--cache-mb 64 1024]

For each size, an index of synthetic copies of the template's models (bench/memory.py
synthetic_index); for each budget, a fresh process loads it (Pipeline.from_settings), reads
VmRSS, registers 10 queries (top_k=3: 20 models re-ranked each), then reads the arrays of every
model once (a long-lived process that has served each model), and reads VmRSS again."""

import argparse
import json
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

from bench.memory import synthetic_index

CHILD = r"""
import json, sys, numpy as np
from bench.memory import process_memory_kib
from index.model_cache import ARRAYS
from service.pipeline import Pipeline
from service.settings import Settings
folder, cache_mb = sys.argv[1], float(sys.argv[2])
pipe = Pipeline.from_settings(Settings(index_dir=folder, catalog={"cache_mb": cache_mb}))
import os
pid = os.getpid()
rows = {"loaded": process_memory_kib(pid)["rss_kib"]}
cats = pipe.index.categories
if cats:
    for i in range(10):
        cat = cats[sorted(cats)[i % len(cats)]]
        m = cat.get(cat.cad_ids[(i * 7919) % len(cat)])
        pipe.register(m.xyz * np.float32(cat.scale), cat.category, top_k=3, seed=0)
    rows["served_10"] = process_memory_kib(pid)["rss_kib"]
    for cat in cats.values():
        for cad_id in cat.cad_ids:
            cat.get(cad_id).arrays()
    rows["read_all"] = process_memory_kib(pid)["rss_kib"]
rows["cache_mib"] = ARRAYS.nbytes / 2**20
rows["geometry_mib"] = pipe.engine.geometry.nbytes / 2**20
print(json.dumps(rows))
"""


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(prog="python -m bench.catalog_memory", description=__doc__)
    parser.add_argument("--index", type=Path, default=Path(".cache/demo-index"))
    parser.add_argument("--models", type=int, nargs="+", default=[0, 5000, 10000])
    parser.add_argument("--cache-mb", type=float, nargs="+", default=[64.0, 1024.0])
    args = parser.parse_args(argv)
    print("| models | cache MiB | RSS loaded | RSS after 10 requests | RSS after every model read"
          " | arrays cached | geometry cached |")
    print("|---:|---:|---:|---:|---:|---:|---:|")
    with tempfile.TemporaryDirectory(prefix="corsair-catalog-memory-") as tmp:
        for n in args.models:
            folder = Path(tmp) / f"n{n}"
            synthetic_index(args.index, folder, n)
            for mb in args.cache_mb:
                out = subprocess.run([sys.executable, "-c", CHILD, str(folder), str(mb)],
                                     check=True, capture_output=True, text=True)  # fmt: skip
                r = json.loads(out.stdout.strip().splitlines()[-1])
                rss = ("loaded", "served_10", "read_all")
                mib = {k: v / 1024 for k, v in r.items() if k in rss}
                print(f"| {n} | {mb:g} | {mib['loaded']:.0f} | {mib.get('served_10', 0):.0f} | "
                      f"{mib.get('read_all', 0):.0f} | {r['cache_mib']:.0f} | "
                      f"{r['geometry_mib']:.0f} |", flush=True)
            shutil.rmtree(folder)


if __name__ == "__main__":
    main()

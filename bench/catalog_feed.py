"""How fast two replicas on one PostgreSQL catalog converge after a write (issue 23).

    python -m bench.catalog_feed [--models 1000 10000 100000] [--writes 300] [--voxels 64]
        [--url postgresql://.../<database to recreate>]

For each catalog size, an empty database is seeded by COPY with that many synthetic chairs
(bench/catalog_writes.py seed_postgres: copies of one generated chair, classical features, cut to
`--voxels` voxels, with random global descriptors), then two replicas are loaded from it in this
process, each with its own store, pipeline and change follower (service/reload.py), as two
`corsair serve` processes would be. Replica A then writes `--writes` models, one at a time
(already encoded, with the generated chair's whole arrays: the encoder's time is not the
catalog's), alternating new models, replacements and deletes; after each, the time until replica
B serves the change is measured by polling B's index every 0.2 ms. Reported per size: the write's
commit time on A and the convergence time on B (from A's commit to B serving it), p50, p90, p99
and max, in ms. The database is dropped and created again per size; without --url, a throwaway
PostgreSQL with fsync on (bench/pgserver.py) is started and removed at the end.
"""

import argparse
import json
import time

import numpy as np

from bench.catalog_writes import (
    Copies,
    exit_on_sigterm,
    local_postgres,
    percentiles,
    recreate_database,
    seed_postgres,
    template,
)
from index.store import CadModel
from service.features.classical import ClassicalExtractor
from service.library import CadLibrary
from service.pipeline import Pipeline
from service.reload import ChangeFollower
from service.settings import Settings


def _replica(url: str):
    settings = Settings(catalog={"url": url}, features={"models": {}})
    pipeline = Pipeline.from_settings(settings)
    library = CadLibrary(pipeline)
    follower = ChangeFollower(library.store, library.deltas, pipeline.index.seq, 0.1).start()
    follower.connected.wait(10)
    return pipeline, library, follower


def _served(pipeline: Pipeline, cad_id: str, version: int | None) -> bool:
    """Whether `pipeline` serves cad_id at `version` (None: does not serve it)."""
    chairs = pipeline.index.categories["chair"]
    if version is None:
        return cad_id not in chairs
    return cad_id in chairs and chairs.get(cad_id).version == version


def run(url: str, n_models: int, writes: int, voxels: int = 64, seed: int = 0) -> dict:
    recreate_database(url)
    base = template(ClassicalExtractor())
    seed_postgres(url, base, n_models, voxels, seed)
    full = base.models[0]
    rng = np.random.default_rng(seed + 1)

    def model(cad_id: str) -> CadModel:
        g = rng.normal(size=full.global_.shape).astype(np.float32)
        return CadModel(cad_id, "chair", "bench", full.xyz, full.local, g)

    header = dict(symmetry_classes=base.symmetry_classes, extractor=base.extractor,
                  scale=base.scale)  # fmt: skip
    a, b = _replica(url), _replica(url)
    if len(b[0].index.categories["chair"]) != n_models:
        raise RuntimeError(f"replica B loaded {len(b[0].index.categories['chair'])} models")
    commit_ms, converge_ms = [], []
    for i in range(writes):
        kind = ("new", "replace", "delete")[i % 3]
        cad_id = f"c{i % n_models:06d}" if kind == "replace" else f"w{i // 3:06d}"
        t0 = time.perf_counter()
        if kind == "delete":
            out = a[1].store.delete("chair", cad_id, if_match=None)
            version = None
        else:
            out = a[1].store.upsert(model(cad_id), if_match=None, **header)
            version = out.model.version
        t1 = time.perf_counter()
        deadline = t1 + 10.0
        while not _served(b[0], cad_id, version):
            if time.perf_counter() > deadline:
                raise RuntimeError(f"replica B did not converge on write {i} in 10 s")
            time.sleep(0.0002)
        t2 = time.perf_counter()
        commit_ms.append((t1 - t0) * 1e3)
        converge_ms.append((t2 - t1) * 1e3)
    for _, library, follower in (a, b):
        follower.stop()
        library.close()
    return {
        "models": n_models,
        "writes": writes,
        "seeded_voxels": len(Copies(base, voxels).xyz),
        "commit_ms": percentiles(commit_ms),
        "converge_ms": percentiles(converge_ms),
    }


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(prog="python -m bench.catalog_feed", description=__doc__)
    parser.add_argument("--url", help="postgresql://.../<database to recreate>; default: a "
                        "throwaway server with fsync on")  # fmt: skip
    parser.add_argument("--models", type=int, nargs="+", default=[1000, 10000])
    parser.add_argument("--writes", type=int, default=300)
    parser.add_argument("--voxels", type=int, default=64,
                        help="voxels of each seeded copy (0: the whole model)")  # fmt: skip
    args = parser.parse_args(argv)
    exit_on_sigterm()
    with local_postgres(args.url) as url:
        for n in args.models:
            print(json.dumps(run(url, n, args.writes, args.voxels)), flush=True)


if __name__ == "__main__":
    main()

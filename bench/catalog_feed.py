"""How fast two replicas on one PostgreSQL catalog converge (issue 23).

    python -m bench.catalog_feed --url postgresql://corsair@127.0.0.1:5432/bench --models 100 2000

For each catalog size, an empty database is filled with that many synthetic chairs (the arrays
of a generated chair, random global descriptors), then two replicas are loaded from it in this
process, each with its own store, pipeline and change follower (service/reload.py), as two
`corsair serve` processes would be. Replica A then writes `--writes` models, one at a time
(already encoded: the encoder's time is not the catalog's), alternating new models, replacements
and deletes; after each, the time until replica B serves the change is measured by polling B's
index every 0.2 ms. Reported per size: the write's commit time on A and the convergence time on
B, median and max, in ms. The database named in --url is dropped and created again per size.
"""

import argparse
import json
import statistics
import time

import numpy as np
import psycopg

from index.store import CadModel
from model.demo import build_generated
from service.features.classical import ClassicalExtractor
from service.library import CadLibrary
from service.pipeline import Pipeline
from service.reload import ChangeFollower
from service.settings import Settings


def _recreate(url: str) -> None:
    server, name = url.rsplit("/", 1)
    with psycopg.connect(f"{server}/postgres", autocommit=True) as conn:
        conn.execute(f"DROP DATABASE IF EXISTS {name} WITH (FORCE)")
        conn.execute(f"CREATE DATABASE {name}")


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


def run(url: str, n_models: int, writes: int, seed: int = 0) -> dict:
    _recreate(url)
    base = build_generated("chair", 1, ClassicalExtractor(), 2, seed=0, progress=False)
    template = base.models[0]
    rng = np.random.default_rng(seed)

    def model(cad_id: str) -> CadModel:
        g = rng.normal(size=template.global_.shape).astype(np.float32)
        return CadModel(cad_id, "chair", "bench", template.xyz, template.local, g)

    header = dict(symmetry_classes=2, extractor=base.extractor, scale=base.scale)
    seeded = _replica(url)  # creates the schema; its store fills the catalog
    for i in range(n_models):
        seeded[1].store.catalog.upsert_model(model(f"c{i:06d}"), **header)
    seeded[2].stop()
    seeded[1].close()
    a, b = _replica(url), _replica(url)
    assert len(b[0].index.categories["chair"]) == n_models
    commit_ms, converge_ms = [], []
    for i in range(writes):
        kind = ("new", "replace", "delete")[i % 3]
        cad_id = f"w{i // 3:06d}" if kind != "replace" else f"c{i % n_models:06d}"
        if kind == "delete":
            cad_id = f"w{i // 3:06d}"
            t0 = time.perf_counter()
            out = a[1].store.delete("chair", cad_id, if_match=None)
            version = None
        else:
            m = model(cad_id)
            t0 = time.perf_counter()
            out = a[1].store.upsert(m, if_match=None, **header)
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
        assert out.seq > 0
    for _, library, follower in (a, b):
        follower.stop()
        library.close()

    def stats(xs):
        return {"median": round(statistics.median(xs), 2), "max": round(max(xs), 2)}

    return {"models": n_models, "writes": writes, "commit_ms": stats(commit_ms),
            "converge_ms": stats(converge_ms)}  # fmt: skip


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--url", required=True, help="postgresql://.../<database to recreate>")
    parser.add_argument("--models", type=int, nargs="+", default=[100, 2000])
    parser.add_argument("--writes", type=int, default=150)
    args = parser.parse_args()
    for n in args.models:
        print(json.dumps(run(args.url, n, args.writes)))


if __name__ == "__main__":
    main()

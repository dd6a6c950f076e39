"""POST /models latency against the catalog's size, on either store (issue 23), and the fast
seeding of large PostgreSQL catalogs that the catalog benchmarks share.

    python -m bench.catalog_writes [--models 1000 10000 100000] [--writes 50] [--voxels 64]
        [--store postgres|folder] [--url postgresql://.../<database>]

For each size, a catalog of that many synthetic chairs in one category is seeded without the
service: a generated chair encoded by the extractor that the server will use for chairs, and
copies of it whose points and local features are that model's first `--voxels` voxels (0: all
of them) and whose global descriptors are the model's own times uniform noise in [0.5, 1.5).
PostgreSQL is seeded by COPY (`seed_postgres`), each size in its own database
(<database>_<size>, recreated), a folder by one write_category. Then:

1. the store's own write: `--direct-writes` upserts per size of the encoded chair through the
   store (index/stores.py) in this process, before any server runs (store ms);
2. a fresh `corsair serve` per size (CORSAIR_CATALOG__URL, or --index for a folder), all running
   at once, each warmed by `--warm` uploads; then `--writes` rounds from one client, one upload
   at a time: each round sends the same 5,000-point generated chair (8 shapes in turn, in the
   SDK's base64 form) to every size's server in a random order, a new cad_id and a replacement
   of a random seeded one in turn. Client wall time (http ms), and the server's own time (the
   growth of its `corsair_http_request_duration_seconds_sum` for POST /models on GET /metrics:
   server ms); the paired ratio is the median of each round's time over the smallest size's;
3. the encoder's share: the same clouds encoded in this process (encode ms), median.

Without --url, a throwaway PostgreSQL with fsync on (bench/pgserver.py, durable=True) is
started and removed at the end. One JSON line per size, then one with the p50 ratio of the
largest size to the smallest.
"""

import argparse
import json
import re
import shutil
import signal
import statistics
import subprocess
import sys
import tempfile
import time
from collections.abc import Iterator
from contextlib import ExitStack, contextmanager
from pathlib import Path

import numpy as np

from index.store import CadModel, CategoryData

CATEGORY = "chair"
UPLOAD_POINTS = 5_000
UPLOAD_SHAPES = 8  # generated chairs sent in turn
_MODELS_SUM = re.compile(
    r'^corsair_http_request_duration_seconds_sum\{route="/models"\} (\S+)$', re.M
)


def template(extractor=None) -> CategoryData:
    """One generated chair encoded by `extractor` (default: chair_extractor()), as a one-model
    category with its G and scale."""
    from model.demo import build_generated
    from service.settings import Settings

    settings = Settings()
    extractor = extractor or chair_extractor()
    g = settings.matching.symmetry_classes.get(CATEGORY, settings.matching.default_symmetry_classes)
    return build_generated(CATEGORY, 1, extractor, g, seed=0, progress=False)


class Copies:
    """Synthetic models of `base`'s one model: cad_id `c%06d`, arrays cut to `voxels` rows (0:
    all), descriptors the model's own times uniform noise in [0.5, 1.5), reproducible."""

    def __init__(self, base: CategoryData, voxels: int, seed: int = 0):
        m = base.models[0]
        n = len(m.xyz) if voxels <= 0 else min(voxels, len(m.xyz))
        self.xyz = np.ascontiguousarray(m.xyz[:n], dtype="<f4")
        self.local = np.ascontiguousarray(m.local[:n], dtype="<f4")
        self.global_ = np.asarray(m.global_, dtype="<f4")
        self.rng = np.random.default_rng(seed)

    def descriptor(self) -> np.ndarray:
        noise = self.rng.uniform(0.5, 1.5, self.global_.shape).astype("<f4")
        return self.global_ * noise

    def model(self, i: int, version: int = 1) -> CadModel:
        source = f"synthetic:copy-{i}"
        return CadModel(f"c{i:06d}", CATEGORY, source, self.xyz, self.local, self.descriptor(),
                        None, version)  # fmt: skip


def seed_postgres(url: str, base: CategoryData, n_models: int, voxels: int, seed: int = 0) -> None:
    """Fill the (empty) catalog database at `url` with `n_models` Copies of `base` in one
    category, by COPY in one transaction: change i (seq i, an upsert) stores model c{i-1} at
    version i, as n single-model writes would have."""
    import psycopg
    from psycopg.types.json import Jsonb

    from index.postgres import codec, connect

    connect(url).close()  # creates the schema
    copies = Copies(base, voxels, seed)
    xyz, local = codec.encode(copies.xyz), codec.encode(copies.local)
    ref = base.models[0]
    with psycopg.connect(url) as conn, conn.transaction():
        conn.execute(
            "INSERT INTO categories"
            " (name, scale, extractor, symmetry_classes, local_channels, global_dim)"
            " VALUES (%s, %s, %s, %s, %s, %s)",
            (CATEGORY, base.scale, Jsonb(base.extractor), base.symmetry_classes,
             ref.local.shape[1], ref.global_.shape[0]),
        )  # fmt: skip
        with conn.cursor() as cur:
            with cur.copy("COPY changes (seq, category, cad_id, kind, version) FROM STDIN") as cp:
                for i in range(n_models):
                    cp.write_row((i + 1, CATEGORY, f"c{i:06d}", "upsert", i + 1))
            columns = (
                "category, cad_id, version, source, n_points, global_, global_shape,"
                " global_dtype, xyz, xyz_shape, xyz_dtype, local, local_shape, local_dtype"
            )
            with cur.copy(f"COPY models ({columns}) FROM STDIN") as cp:
                for i in range(n_models):
                    g = codec.encode(copies.descriptor())
                    cp.write_row((CATEGORY, f"c{i:06d}", i + 1, f"synthetic:copy-{i}",
                                  len(copies.xyz), *g, *xyz, *local))  # fmt: skip
        if n_models:
            conn.execute("SELECT setval(pg_get_serial_sequence('changes', 'seq'), %s)", (n_models,))
    with psycopg.connect(url, autocommit=True) as conn:
        conn.execute("VACUUM ANALYZE")


def seed_folder(folder: Path, base: CategoryData, n_models: int, voxels: int, seed: int = 0):
    """An index folder of `n_models` Copies of `base` in one category, one write_category."""
    from index.store import write_category

    copies = Copies(base, voxels, seed)
    models = tuple(copies.model(i) for i in range(n_models))
    write_category(folder, CategoryData(CATEGORY, base.symmetry_classes, base.extractor, models,
                                        base.scale))  # fmt: skip


def exit_on_sigterm() -> None:
    """Make SIGTERM exit through the context managers, so servers started here are stopped."""

    def stop(signum, frame):
        raise SystemExit(128 + signum)

    signal.signal(signal.SIGTERM, stop)


def recreate_database(url: str) -> None:
    """Drop the database `url` names (with its connections) and create it empty."""
    import psycopg

    server, name = url.rsplit("/", 1)
    with psycopg.connect(f"{server}/postgres", autocommit=True) as conn:
        conn.execute(f'DROP DATABASE IF EXISTS "{name}" WITH (FORCE)')
        conn.execute(f'CREATE DATABASE "{name}"')


@contextmanager
def local_postgres(url: str | None) -> Iterator[str]:
    """`url`, or that of a database `bench` on a throwaway server with fsync on."""
    if url is not None:
        yield url
        return
    from bench.pgserver import LocalPostgres

    with LocalPostgres.start(durable=True) as pg:
        yield pg.create_database("bench")


@contextmanager
def serving(location: str) -> Iterator[tuple[str, int]]:
    """A `corsair serve` on the catalog at `location` (a postgresql:// URL or a folder) on a
    free port; yields (URL, pid) once /ready answers, and stops it when the block ends."""
    import os

    import httpx

    from bench.server import _wait_healthy, free_port
    from index.stores import is_postgres

    port = free_port()
    cmd = [str(Path(sys.executable).parent / "corsair"), "serve", "--port", str(port),
           "--log-level", "warning"]  # fmt: skip
    env = dict(os.environ)
    if is_postgres(location):
        env["CORSAIR_CATALOG__URL"] = location
    else:
        cmd += ["--index", location]
    with tempfile.TemporaryFile() as log:
        proc = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, env=env)
        try:
            url = f"http://127.0.0.1:{port}"
            _wait_healthy(httpx, url, proc, log)
            yield url, proc.pid
        finally:
            proc.terminate()
            try:
                proc.wait(timeout=30)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()


def percentiles(xs: list[float]) -> dict:
    """p50, p90, p99 (numpy's linear interpolation between ranks) and max, rounded."""
    a = np.asarray(xs, dtype=np.float64)
    out = {f"p{q}": round(float(np.percentile(a, q)), 2) for q in (50, 90, 99)}
    return out | {"max": round(float(a.max()), 2)}


def upload_clouds(count: int = UPLOAD_SHAPES) -> list[np.ndarray]:
    from model.shapes import generate

    return [generate(CATEGORY, 1000 + k).sample(UPLOAD_POINTS, seed=k) for k in range(count)]


def chair_extractor():
    """The extractor that a server started in this environment encodes chairs with."""
    from service.factories import get_extractors
    from service.settings import Settings

    return get_extractors(Settings()).for_category(CATEGORY)


def encode_ms(extractor, base: CategoryData, clouds: list[np.ndarray], repeats: int = 2) -> float:
    """Median ms of `extractor` on the upload clouds in this process, after one untimed run."""
    extractor.extract(clouds[0] / np.float32(base.scale))
    times = []
    for cloud in clouds * repeats:
        t0 = time.perf_counter()
        extractor.extract(cloud / np.float32(base.scale))
        times.append((time.perf_counter() - t0) * 1e3)
    return round(statistics.median(times), 2)


class Writes:
    """The cad_ids one catalog size is written with: a new one and a replacement of a random
    seeded one in turn (only new ones when nothing was seeded)."""

    def __init__(self, n_models: int, prefix: str, seed: int):
        self.n_models, self.prefix = n_models, prefix
        self.rng, self.count = np.random.default_rng(seed), 0

    def next(self) -> tuple[str, bool]:
        """(cad_id, whether it is new)."""
        new = self.count % 2 == 0 or self.n_models == 0
        seeded = f"c{int(self.rng.integers(max(self.n_models, 1))):06d}"
        cad_id = f"{self.prefix}-{self.count:04d}" if new else seeded
        self.count += 1
        return cad_id, new


def direct_writes(locations: dict[int, str], base: CategoryData, count: int) -> dict:
    """{size: ms of `count` upserts of base's (encoded) model through its store}, after 2
    untimed each; the sizes take turns in a random order each round."""
    from index.stores import open_store

    m, order = base.models[0], np.random.default_rng(3)
    header = dict(symmetry_classes=base.symmetry_classes, extractor=base.extractor,
                  scale=base.scale)  # fmt: skip
    stores = {n: open_store(loc, ttl_s=60.0, max_keys=100) for n, loc in locations.items()}
    writes = {n: Writes(n, "direct", 1) for n in locations}
    times: dict[int, list[float]] = {n: [] for n in locations}
    try:
        for r in range(count + 2):
            for n in order.permutation(list(locations)):
                cad_id, _ = writes[n].next()
                model = CadModel(cad_id, CATEGORY, "bench", m.xyz, m.local, m.global_)
                t0 = time.perf_counter()
                stores[n].upsert(model, if_match=None, **header)
                if r >= 2:
                    times[n].append((time.perf_counter() - t0) * 1e3)
    finally:
        for store in stores.values():
            store.close()
    return times


def http_writes(urls: dict[int, str], clouds: list, warm: int, count: int) -> dict:
    """{size: [(new, client ms, server ms)] of `count` POST /models after `warm` untimed}, one
    at a time: each round sends the same cloud to every size's server, in a random order."""
    import httpx

    from service.api.points import encode_points

    bodies, order = [encode_points(c) for c in clouds], np.random.default_rng(4)
    clients = {n: httpx.Client(base_url=url, timeout=300.0) for n, url in urls.items()}
    writes = {n: Writes(n, "upload", 2) for n in urls}
    served = {n: _server_seconds(c) for n, c in clients.items()}
    rows: dict[int, list[tuple[bool, float, float]]] = {n: [] for n in urls}
    try:
        for r in range(warm + count):
            for n in order.permutation(list(urls)):
                cad_id, new = writes[n].next()
                body = {"cad_id": cad_id, "category": CATEGORY, "points": bodies[r % len(bodies)]}
                t0 = time.perf_counter()
                answer = clients[n].post("/models", json=body)
                wall = (time.perf_counter() - t0) * 1e3
                if answer.status_code != (201 if new else 200):
                    raise RuntimeError(f"POST /models {cad_id}: {answer.status_code} "
                                       f"{answer.text[:300]}")  # fmt: skip
                now = _server_seconds(clients[n])
                if r >= warm:
                    rows[n].append((new, wall, (now - served[n]) * 1e3))
                served[n] = now
    finally:
        for client in clients.values():
            client.close()
    return rows


def _server_seconds(client) -> float:
    """The server's total seconds spent on POST /models so far (its /metrics)."""
    found = _MODELS_SUM.search(client.get("/metrics").text)
    return float(found.group(1)) if found else 0.0


def seed(location: str, base: CategoryData, n_models: int, voxels: int) -> float:
    """Seed the catalog at `location` (a postgresql:// URL, recreated; or a folder, replaced)
    with n_models Copies; returns the seconds it took."""
    from index.stores import is_postgres

    t0 = time.perf_counter()
    if is_postgres(location):
        recreate_database(location)
        seed_postgres(location, base, n_models, voxels)
    else:
        shutil.rmtree(location, ignore_errors=True)
        seed_folder(Path(location), base, n_models, voxels)
    return time.perf_counter() - t0


def row(n_models: int, uploads: list, direct: list[float], first: list | None) -> dict:
    """One size's figures; `first`: the smallest size's uploads, for the paired ratio."""
    walls = [w for _, w, _ in uploads]
    out = {
        "models": n_models,
        "writes": len(uploads),
        "http_ms": percentiles(walls),
        "http_p50_new_ms": round(statistics.median(w for new, w, _ in uploads if new), 2),
        "server_ms": percentiles([s for *_, s in uploads]),
        "store_ms": percentiles(direct),
    }
    replaced = [w for new, w, _ in uploads if not new]
    if replaced:
        out["http_p50_replace_ms"] = round(statistics.median(replaced), 2)
    if first is not None:  # the same round's upload (the same cloud) to the smallest catalog
        ratios = [w / f[1] for (_, w, _), f in zip(uploads, first, strict=True)]
        out["paired_ratio_to_smallest"] = round(statistics.median(ratios), 2)
    return out


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(prog="python -m bench.catalog_writes", description=__doc__)
    parser.add_argument("--store", choices=("postgres", "folder"), default="postgres")
    parser.add_argument("--url", help="postgresql://.../<database>: each size's database is "
                        "<database>_<size>, recreated; default: a throwaway server with fsync "
                        "on")  # fmt: skip
    parser.add_argument("--models", type=int, nargs="+", default=[1000, 10000, 100000])
    parser.add_argument("--writes", type=int, default=50, help="timed uploads per size")
    parser.add_argument("--warm", type=int, default=5, help="untimed uploads first")
    parser.add_argument("--direct-writes", type=int, default=20, help="store writes per size")
    parser.add_argument("--voxels", type=int, default=64,
                        help="voxels of each seeded copy (0: the whole model)")  # fmt: skip
    args = parser.parse_args(argv)
    exit_on_sigterm()
    sizes = sorted(set(args.models))
    extractor = chair_extractor()
    base, clouds = template(extractor), upload_clouds()
    with tempfile.TemporaryDirectory(prefix="corsair-catalog-writes-") as tmp, ExitStack() as stack:
        if args.store == "postgres":
            db = stack.enter_context(local_postgres(args.url))
            locations = {n: f"{db}_{n}" for n in sizes}
        else:
            locations = {n: str(Path(tmp) / f"index-{n}") for n in sizes}
        seeded = {n: seed(loc, base, n, args.voxels) for n, loc in locations.items()}
        direct = direct_writes(locations, base, args.direct_writes)
        t0 = time.perf_counter()
        urls = {n: stack.enter_context(serving(loc))[0] for n, loc in locations.items()}
        ready_s = time.perf_counter() - t0
        uploads = http_writes(urls, clouds, args.warm, args.writes)
    encoder = encode_ms(extractor, base, clouds)
    common = {"seeded_voxels": len(Copies(base, args.voxels).xyz),
              "upload_voxels": len(base.models[0].xyz), "encode_ms": encoder,
              "servers_ready_s": round(ready_s, 1)}  # fmt: skip
    rows = []
    for n in sizes:
        first = uploads[sizes[0]] if n != sizes[0] else None
        rows.append({"store": args.store, **row(n, uploads[n], direct[n], first), **common,
                     "seed_s": round(seeded[n], 1)})  # fmt: skip
        print(json.dumps(rows[-1]), flush=True)
    ratio = rows[-1]["http_ms"]["p50"] / rows[0]["http_ms"]["p50"]
    print(json.dumps({"p50_ratio": round(ratio, 2), "from": sizes[0], "to": sizes[-1]}))


if __name__ == "__main__":
    main()

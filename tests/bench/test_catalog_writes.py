"""bench/catalog_writes.py: the COPY seeding leaves a catalog that single writes would have
left, and the benchmark runs end to end at a tiny size on both stores (a real `corsair serve`;
a throwaway PostgreSQL). No timing is asserted: only the JSON's shape and its order."""

import json

import psycopg
import pytest

from bench import catalog_writes
from bench.catalog_writes import Copies, seed_postgres, template
from index.postgres import connect
from service.features.classical import ClassicalExtractor

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def base():
    return template(ClassicalExtractor())


def test_seeded_catalog_is_what_single_writes_would_leave(db_url, base):
    seed_postgres(db_url, base, 50, voxels=16)
    with connect(db_url) as catalog:
        snapshot = catalog.load()
        assert snapshot.seq == catalog.last_seq() == 50
        chairs = snapshot.categories["chair"]
        assert chairs.extractor == base.extractor and chairs.scale == base.scale
        assert [m.version for m in chairs.models] == list(range(1, 51))
        assert {m.xyz.shape for m in chairs.models} == {(16, 3)}
        assert len({m.global_.tobytes() for m in chairs.models}) == 50
        # the change sequence goes on after the seeded changes
        model = Copies(base, 16).model(50)
        header = dict(symmetry_classes=base.symmetry_classes, extractor=base.extractor)
        written = catalog.upsert_model(model, **header, scale=base.scale)
        assert written.version == written.seq == 51 and written.created


def _ordered(stats: dict) -> bool:
    return 0 < stats["p50"] <= stats["p90"] <= stats["p99"] <= stats["max"]


def _check(row: dict, store: str, n_models: int, writes: int) -> None:
    assert (row["store"], row["models"], row["writes"]) == (store, n_models, writes)
    for key in ("http_ms", "server_ms", "store_ms"):
        assert _ordered(row[key]), (key, row[key])
    # the server's own time is part of the client's
    assert row["server_ms"]["p50"] <= row["http_ms"]["p50"]
    assert row["encode_ms"] > 0 and row["http_p50_new_ms"] > 0 and row["http_p50_replace_ms"] > 0
    assert row["seeded_voxels"] <= row["upload_voxels"]


def test_postgres_at_a_tiny_size(db_url, capsys):
    argv = ["--url", db_url, "--models", "20", "50", "--writes", "3", "--warm", "1",
            "--direct-writes", "2", "--voxels", "16"]  # fmt: skip
    catalog_writes.main(argv)
    *rows, summary = [json.loads(line) for line in capsys.readouterr().out.splitlines()]
    for row, n in zip(rows, (20, 50), strict=True):
        _check(row, "postgres", n, 3)
        assert row["seeded_voxels"] == 16
    assert summary["from"] == 20 and summary["to"] == 50 and summary["p50_ratio"] > 0
    try:  # each size in its own database, <database>_<size>
        with connect(f"{db_url}_50") as catalog:
            chairs = catalog.load().categories["chair"]
            # seeded, then 2 of the 4 direct writes and 2 of the 4 uploads new
            assert len(chairs.models) == 50 + 2 + 2
    finally:
        server, name = db_url.rsplit("/", 1)
        with psycopg.connect(f"{server}/postgres", autocommit=True) as conn:
            for n in (20, 50):
                conn.execute(f"DROP DATABASE IF EXISTS {name}_{n} WITH (FORCE)")


def test_folder_at_a_tiny_size(capsys):
    argv = ["--store", "folder", "--models", "20", "--writes", "2", "--warm", "1",
            "--direct-writes", "2", "--voxels", "0"]  # fmt: skip
    catalog_writes.main(argv)
    row, summary = [json.loads(line) for line in capsys.readouterr().out.splitlines()]
    _check(row, "folder", 20, 2)
    assert row["seeded_voxels"] == row["upload_voxels"]
    assert summary["p50_ratio"] == 1.0

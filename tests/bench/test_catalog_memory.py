"""bench/catalog_memory.py at a tiny size, on a folder and on a throwaway PostgreSQL: one fresh
process per row, its RSS at each step, and caches within their budget. No RSS is asserted
beyond being there and positive: it depends on the machine."""

import json

import pytest

from bench import catalog_memory

pytestmark = pytest.mark.slow


def _rows(capsys) -> list[dict]:
    return [json.loads(line) for line in capsys.readouterr().out.splitlines()]


def test_postgres_rows(db_url, capsys):
    argv = ["--store", "postgres", "--url", db_url, "--models", "40", "--cache-mb", "0.05",
            "--voxels", "16"]  # fmt: skip
    catalog_memory.main(argv)
    (row,) = _rows(capsys)
    assert (row["store"], row["models"], row["cache_mb"], row["seeded_voxels"]) == (
        "postgres", 40, 0.05, 16,
    )  # fmt: skip
    assert set(row["rss_mib"]) == {"loaded", "served_10", "read_all"}
    assert all(v > 0 for v in row["rss_mib"].values())
    assert row["array_reads_10_requests"] > 0
    # 40 models of 16 voxels: more than 0.05 MiB holds, so the LRU is full and bounded
    assert 40 * row["arrays_kib_per_model"] / 1024 > 0.05 >= row["arrays_cached_mib"] > 0


def test_folder_rows(small_index, capsys):
    catalog_memory.main(["--index", str(small_index), "--models", "0", "6", "--cache-mb", "64"])
    empty, six = _rows(capsys)
    assert (empty["store"], empty["models"], set(empty["rss_mib"])) == ("folder", 0, {"loaded"})
    assert six["models"] == 6 and set(six["rss_mib"]) == {"loaded", "served_10", "read_all"}
    assert 0 < six["arrays_cached_mib"] <= 64

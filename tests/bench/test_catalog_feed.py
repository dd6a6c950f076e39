"""bench/catalog_feed.py at a tiny size on a throwaway PostgreSQL: every write converges, and
the JSON has the percentiles the docs quote. No timing is asserted beyond their order."""

import json

import pytest

from bench import catalog_feed

pytestmark = pytest.mark.slow


def test_two_replicas_converge_at_a_tiny_size(db_url, capsys):
    catalog_feed.main(["--url", db_url, "--models", "50", "--writes", "6", "--voxels", "16"])
    (row,) = [json.loads(line) for line in capsys.readouterr().out.splitlines()]
    assert (row["models"], row["writes"], row["seeded_voxels"]) == (50, 6, 16)
    for key in ("commit_ms", "converge_ms"):
        stats = row[key]
        assert 0 < stats["p50"] <= stats["p90"] <= stats["p99"] <= stats["max"] < 10_000

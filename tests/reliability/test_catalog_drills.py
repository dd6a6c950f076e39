"""The catalog drills (bench/drill/catalog/), smaller: two real `corsair serve` replicas on one
throwaway PostgreSQL. `corsair drill --catalog` runs them at the issue's size."""

import os

import pytest

from bench import pgserver
from bench.drill.catalog import (
    CONVERGENCE_BOUND_S,
    RECOVERY_BOUND_S,
    create_race_drill,
    db_restart_drill,
    kill_drill,
    replicas,
    seeded_catalog,
    writers_drill,
)

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def cluster(small_index, tmp_path_factory):
    """One PostgreSQL and two replicas on it, shared by the drills (starting replicas is most of
    their time): the kill drill replaces one in the list, the restart drill stops the database.
    Skips where the server binaries are missing, except under CI=true, where that fails."""
    why = pgserver.missing()
    if why:
        if os.environ.get("CI") == "true":
            pytest.fail(why)
        pytest.skip(why)
    work = tmp_path_factory.mktemp("catalog-drills")
    with seeded_catalog(small_index, work) as catalog, replicas(catalog, "replica") as servers:
        yield catalog, servers


def test_concurrent_writers_are_served_by_both_replicas_within_the_bound(cluster):
    r = writers_drill(cluster[0], writers=2, uploads=10, shared=2, servers=cluster[1])
    assert r["problems"] == [], r
    assert r["acknowledged"] == r["uploads"] == 20, r  # each upload retried past its 503s
    assert r["replaced"] > 0, r  # writers replaced each other's shared cad_ids
    assert r["failed"] == r["lost"] == r["unanswered"] == 0, r
    assert r["convergence_max_s"] <= CONVERGENCE_BOUND_S and r["over_bound"] == 0, r


def test_sigkill_of_a_replica_mid_upload_loses_no_acknowledged_model(cluster):
    r = kill_drill(cluster[0], rounds=1, threads=1, kill_after_s=(0.2, 0.6), servers=cluster[1])
    assert r["problems"] == [], r
    assert r["acknowledged_before_kill"] > 0 and r["cut_off"] > 0, r  # the kills cut uploads off
    assert r["failed"] == r["lost"] == r["unanswered_survivor"] == 0, r


def test_a_database_restart_gives_only_2xx_and_503_then_recovers(cluster):
    catalog, servers = cluster
    r = db_restart_drill(catalog, ("fast", "immediate"), down_s=3.5, warm_s=0.8, servers=servers)
    assert r["problems"] == [], r
    assert r["failed"] == r["lost"] == r["unanswered"] == 0, r
    for mode, m in r["modes"].items():
        assert all(s is not None and s < RECOVERY_BOUND_S for s in m["recovery_s"]), (mode, m)
        assert m["consistent_after_s"] is not None, (mode, m)
        assert m["statuses"]["after"]["upload"].get("201", 0) > 0, (mode, m)


def test_two_replicas_creating_one_category_at_once_never_get_a_500(cluster):
    r = create_race_drill(cluster[0], rounds=3, per_replica=1, servers=cluster[1])
    assert r["problems"] == [], r
    assert r["tried"] == 6 and r["server_errors"] == r["failed"] == 0, r
    assert r["accepted"] + r["conflicts"] == r["tried"], r
    assert r["rounds_without_one_creator"] == 0, r

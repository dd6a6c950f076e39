"""The catalog drills (issue 23): two `corsair serve` replicas on one PostgreSQL catalog
(CORSAIR_CATALOG__URL), on loopback, on a throwaway server (bench/pgserver.py) whose database is
seeded with the drills' index (build_index, as `corsair index migrate` copies it).

- catalog_writers: writer processes upload at once to both replicas (or all to one, so that the
  other only follows); every acknowledged model must be stored at (at least) its acknowledged
  version and served by both replicas within CONVERGENCE_BOUND_S of its acknowledgement.
- catalog_kill: SIGKILL a replica while uploads are in flight to both, start it again: no
  acknowledged model lost.
- catalog_db_restart: stop PostgreSQL under uploads and registrations, start it again: only 2xx
  and 503 with Retry-After, then uploads succeed and both replicas catch up, unrestarted.
- catalog_create_race: both replicas create one new category at once: 2xx or 409, never a 500.

Each drill returns the figures of the other drills (tried, accepted, rejected, failed; lost: an
acknowledged model missing from the database or from a replica) and `problems`, what made it fail
(empty: it passed). `corsair drill --catalog` runs them; tests/reliability/test_catalog_drills.py
runs them smaller.
"""

from bench.drill.catalog.common import (
    CONVERGENCE_BOUND_S,
    RECOVERY_BOUND_S,
    Catalog,
    replicas,
    seeded_catalog,
)
from bench.drill.catalog.faults import db_restart_drill, kill_drill
from bench.drill.catalog.race import create_race_drill
from bench.drill.catalog.report import table, write_doc
from bench.drill.catalog.writers import writers_drill

__all__ = [
    "CONVERGENCE_BOUND_S",
    "RECOVERY_BOUND_S",
    "Catalog",
    "create_race_drill",
    "db_restart_drill",
    "kill_drill",
    "replicas",
    "seeded_catalog",
    "table",
    "write_doc",
    "writers_drill",
]

"""Whole categories written in one transaction: `corsair index build` into a database and
`corsair index migrate` (index/migrate.py). Each model still gets its own change row and
notification, so replicas following the feed apply the write as deltas (or reload, when it is
long), and versions stay the seqs of their changes: they grow and are never reused.

Locking follows writes.py: the categories to clear are locked FOR UPDATE before WRITE_LOCK is
taken; a deadlock with a concurrent single-model writer aborts one of them, and
PostgresCatalog._write runs this one again.
"""

from collections.abc import Callable
from dataclasses import dataclass

import psycopg
from psycopg.types.json import Jsonb

from index import model_cache
from index.postgres import listen, writes
from index.postgres.errors import CatalogError
from index.postgres.listen import CHANNEL, Change, notify
from index.store import CadModel, CategoryData

# Models written per round trip (psycopg's executemany pipelines each batch): large enough that
# the network is not the cost, small enough that a lazily read source holds one batch's arrays.
BATCH = 256


class CatalogNotEmpty(CatalogError, ValueError):
    """The destination of a copy already holds models, and clearing it was not asked for."""


@dataclass(frozen=True)
class BulkResult:
    categories: int  # written
    models: int  # written
    removed: int  # models removed first (the cleared categories')
    seq: int  # the last change's seq; 0 when nothing changed


def write_categories(
    conn: psycopg.Connection,
    categories: tuple[CategoryData, ...],
    *,
    clear: str,
    progress: Callable[[int], None] | None = None,
) -> BulkResult:
    """Write `categories`, each replacing the category of its name; the caller commits.

    clear: "named" removes the named categories' models first and keeps the others (a build);
    "all" removes every category first; "none" requires a catalog without models
    (CatalogNotEmpty otherwise). Models are written in the order of their versions in
    `categories`, so the copy keeps their relative order; each gets its change's seq, in
    batches of BATCH (their arrays read together from a lazily read source, index/model_cache.py;
    `progress(n)` after each)."""
    names = sorted(d.category for d in categories)
    if clear == "all":
        held = conn.execute("SELECT name FROM categories ORDER BY name FOR UPDATE").fetchall()
    else:
        held = conn.execute(
            "SELECT name FROM categories WHERE name = ANY(%s) ORDER BY name FOR UPDATE", (names,)
        ).fetchall()
    conn.execute("SELECT pg_advisory_xact_lock(%s)", (writes.WRITE_LOCK,))
    if clear == "none":
        if conn.execute("SELECT 1 FROM models LIMIT 1").fetchone() is not None:
            raise CatalogNotEmpty("the catalog database already holds models")
    elif clear not in ("named", "all"):
        raise ValueError(f"clear must be 'named', 'all' or 'none', not {clear!r}")
    seq = removed = 0
    cleared = [r[0] for r in held]
    for category, cad_id, version in conn.execute(
        "SELECT category, cad_id, version FROM models WHERE category = ANY(%s)"
        " ORDER BY category, cad_id",
        (cleared,),
    ).fetchall():
        change = writes._record(conn, category, cad_id, "delete", int(version))
        notify(conn, change)
        seq, removed = change.seq, removed + 1
    conn.execute("DELETE FROM models WHERE category = ANY(%s)", (cleared,))
    conn.execute("DELETE FROM categories WHERE name = ANY(%s)", (cleared,))
    for data in categories:
        _insert_category(conn, data)
    ordered = sorted(
        ((m.version, i, j, m) for i, d in enumerate(categories) for j, m in enumerate(d.models)),
        key=lambda t: t[:3],
    )
    models = [t[-1] for t in ordered]
    for start in range(0, len(models), BATCH):
        batch = models[start : start + BATCH]
        seq = _insert_models(conn, batch)
        if progress is not None:
            progress(len(batch))
    return BulkResult(len(categories), len(ordered), removed, seq)


def _insert_models(conn: psycopg.Connection, batch: list[CadModel]) -> int:
    """Each model of `batch` with its change row and notification, as writes.upsert writes one
    (a version is its change's seq); returns the last seq."""
    model_cache.prefetch(batch)  # one query for the batch when the source is a database
    seqs = sorted(
        int(r[0])
        for r in conn.execute(
            "SELECT nextval(pg_get_serial_sequence('changes', 'seq')) FROM generate_series(1, %s)",
            (len(batch),),
        )
    )
    row = conn.execute("SELECT now()").fetchone()  # a change's `at`: its transaction's start
    assert row is not None
    at = row[0]
    pairs = list(zip(seqs, batch, strict=True))
    changes = [Change(s, m.category, m.cad_id, "upsert", s, at) for s, m in pairs]
    with conn.cursor() as cur:
        cur.executemany(
            "INSERT INTO changes (seq, category, cad_id, kind, version, at)"
            " VALUES (%s, %s, %s, %s, %s, %s)",
            [(c.seq, c.category, c.cad_id, c.kind, c.version, c.at) for c in changes],
        )
        cur.executemany(writes.INSERT_MODEL, [writes.model_row(m, s) for s, m in pairs])
        cur.executemany("SELECT pg_notify(%s, %s)", [(CHANNEL, listen.payload(c)) for c in changes])
    return seqs[-1]


def _insert_category(conn: psycopg.Connection, data: CategoryData) -> None:
    ref = data.models[0]
    conn.execute(
        "INSERT INTO categories"
        " (name, scale, extractor, symmetry_classes, local_channels, global_dim)"
        " VALUES (%s, %s, %s, %s, %s, %s)",
        (data.category, data.scale, Jsonb(data.extractor), data.symmetry_classes,
         ref.local.shape[1], ref.global_.shape[0]),
    )  # fmt: skip

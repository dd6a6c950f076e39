"""Uploads and deletes, each one transaction touching a constant number of rows: O(1) in the
size of the catalog, whatever the category holds.

Commit order is seq order. A writer takes WRITE_LOCK (a transaction-level advisory lock, freed
at commit) before it reads the model's version and holds it until it commits, so model writes are
serialised, an If-Match check cannot race another write, and a change's seq is drawn only after
every smaller seq has committed (or rolled back, leaving a gap). A replica that has applied the
changes up to seq s therefore never finds a change <= s committed later. Everything that may wait
on another writer (the idempotency key, creating or locking the category) happens before
WRITE_LOCK is taken, so no writer waits on a row while holding it.

Category rows: a writer holds its category FOR SHARE (many at once); a delete holds it FOR UPDATE
(alone), because it removes the category with its last model.
"""

import json
from dataclasses import asdict, dataclass

import numpy as np
import psycopg
from psycopg.types.json import Jsonb

from index.postgres import codec
from index.postgres.errors import (
    CategoryMismatch,
    IdempotencyConflict,
    ModelNotFound,
    VersionMismatch,
)
from index.postgres.listen import Change, notify
from index.store import EXTRACTOR_IDENTITY, CadModel, IfMatch

WRITE_LOCK = 0x636F_7273_0002


@dataclass(frozen=True)
class UpsertResult:
    version: int  # the model's new version: the seq of its change, never reused
    created: bool  # False: a model with that cad_id was replaced
    category_created: bool
    seq: int


@dataclass(frozen=True)
class DeleteResult:
    version: int  # the version that was deleted
    category_removed: bool  # it was the category's last model
    seq: int


@dataclass(frozen=True)
class CategoryHeader:
    """What a new model must agree with, and what a new category is created with."""

    symmetry_classes: int
    extractor: dict
    scale: float
    local_channels: int
    global_dim: int


def upsert(
    conn: psycopg.Connection,
    model: CadModel,
    header: CategoryHeader,
    if_match: IfMatch | int,
    idempotency: tuple[str, str, float] | None,  # (key, request hash, time to live in s)
) -> UpsertResult:
    """Add or replace `model`; the caller commits."""
    if idempotency is not None:
        first = _claim(conn, *idempotency)
        if first is not None:
            return UpsertResult(**first)
    category_created = _hold_category(conn, model.category, header)
    conn.execute("SELECT pg_advisory_xact_lock(%s)", (WRITE_LOCK,))
    current = _version(conn, model.category, model.cad_id)
    _check_if_match(if_match, model.category, model.cad_id, current)
    change = _record(conn, model.category, model.cad_id, "upsert", None)
    _write_model(conn, model, change.seq)
    notify(conn, change)
    result = UpsertResult(change.seq, current is None, category_created, change.seq)
    if idempotency is not None:
        conn.execute(
            "UPDATE idempotency SET result = %s WHERE key = %s",
            (Jsonb(asdict(result)), idempotency[0]),
        )
    return result


def delete(
    conn: psycopg.Connection, category: str, cad_id: str, if_match: IfMatch | int
) -> DeleteResult:
    """Remove one model, and its category with its last model; the caller commits."""
    held = conn.execute(
        "SELECT 1 FROM categories WHERE name = %s FOR UPDATE", (category,)
    ).fetchone()
    if held is None:
        raise ModelNotFound(f"cad_id {cad_id!r} is not in category {category!r}")
    conn.execute("SELECT pg_advisory_xact_lock(%s)", (WRITE_LOCK,))
    current = _version(conn, category, cad_id)
    if current is None:
        raise ModelNotFound(f"cad_id {cad_id!r} is not in category {category!r}")
    _check_if_match(if_match, category, cad_id, current)
    conn.execute("DELETE FROM models WHERE category = %s AND cad_id = %s", (category, cad_id))
    change = _record(conn, category, cad_id, "delete", current)
    left = conn.execute("SELECT 1 FROM models WHERE category = %s LIMIT 1", (category,)).fetchone()
    if left is None:
        conn.execute("DELETE FROM categories WHERE name = %s", (category,))
    notify(conn, change)
    return DeleteResult(current, left is None, change.seq)


def _check_if_match(if_match: IfMatch | int, category: str, cad_id: str, current: int | None):
    """VersionMismatch unless the model's `current` version (None: absent) satisfies
    `if_match`: a version, a set of versions, or "*" (it exists); None: no condition."""
    if if_match is None:
        return
    if isinstance(if_match, int):
        ok = current == if_match
    else:
        ok = current is not None and (if_match == "*" or current in if_match)
    if not ok:
        raise VersionMismatch(category, cad_id, if_match, current)


def _claim(conn: psycopg.Connection, key: str, request: str, ttl_s: float) -> dict | None:
    """Take the key for this request: None, or the first result when it already had this one.
    A concurrent first use of the key makes this wait for it to commit or roll back."""
    conn.execute("DELETE FROM idempotency WHERE key = %s AND expires_at < now()", (key,))
    taken = conn.execute(
        "INSERT INTO idempotency (key, request_hash, expires_at)"
        " VALUES (%s, %s, now() + make_interval(secs => %s))"
        " ON CONFLICT (key) DO NOTHING RETURNING key",
        (key, request, ttl_s),
    ).fetchone()
    if taken is not None:
        return None
    row = conn.execute(
        "SELECT request_hash, result FROM idempotency WHERE key = %s", (key,)
    ).fetchone()
    if row is None or row[0] != request or row[1] is None:
        raise IdempotencyConflict(key)
    return row[1] if isinstance(row[1], dict) else json.loads(row[1])


def _hold_category(conn: psycopg.Connection, category: str, header: CategoryHeader) -> bool:
    """Create the category or check the model against it, holding it FOR SHARE until commit;
    True when this transaction created it. ON CONFLICT makes a concurrent creator wait for the
    first and then see its row, never fail."""
    while True:
        created = conn.execute(
            "INSERT INTO categories"
            " (name, scale, extractor, symmetry_classes, local_channels, global_dim)"
            " VALUES (%s, %s, %s, %s, %s, %s) ON CONFLICT (name) DO NOTHING RETURNING name",
            (category, header.scale, Jsonb(header.extractor), header.symmetry_classes,
             header.local_channels, header.global_dim),
        ).fetchone()  # fmt: skip
        if created is not None:
            return True
        row = conn.execute(
            "SELECT symmetry_classes, extractor, scale, local_channels, global_dim"
            " FROM categories WHERE name = %s FOR SHARE",
            (category,),
        ).fetchone()
        if row is not None:  # else a delete removed it meanwhile: create it again
            _check_same_features(category, CategoryHeader(*row), header)
            return False


def _check_same_features(category: str, old: CategoryHeader, new: CategoryHeader) -> None:
    """The checks of index.store.upsert_models, with the same messages."""
    if any(old.extractor.get(k) != new.extractor.get(k) for k in EXTRACTOR_IDENTITY):
        theirs = ", ".join(f"{k}={old.extractor.get(k)!r}" for k in EXTRACTOR_IDENTITY)
        ours = ", ".join(f"{k}={new.extractor.get(k)!r}" for k in EXTRACTOR_IDENTITY)
        raise CategoryMismatch(f"category {category!r} was built with {theirs}, not {ours}")
    if (old.local_channels, old.global_dim) != (new.local_channels, new.global_dim):
        raise CategoryMismatch(
            f"features of sizes ({new.local_channels},), ({new.global_dim},) do not match "
            f"category {category!r} (({old.local_channels},), ({old.global_dim},))"
        )
    if not np.isclose(old.scale, new.scale, rtol=1e-9):
        raise CategoryMismatch(
            f"category {category!r} is stored at scale {old.scale:g}; the models to add "
            f"were encoded at {new.scale:g}"
        )


def _version(conn: psycopg.Connection, category: str, cad_id: str) -> int | None:
    row = conn.execute(
        "SELECT version FROM models WHERE category = %s AND cad_id = %s", (category, cad_id)
    ).fetchone()
    return None if row is None else int(row[0])


def _record(
    conn: psycopg.Connection, category: str, cad_id: str, kind: str, version: int | None
) -> Change:
    """Append the change row; an upsert's version is its own seq."""
    row = conn.execute(
        "INSERT INTO changes (seq, category, cad_id, kind, version)"
        " SELECT s, %s, %s, %s, coalesce(%s, s) FROM nextval(pg_get_serial_sequence("
        "'changes', 'seq')) AS s RETURNING seq, version, at",
        (category, cad_id, kind, version),
    ).fetchone()
    if row is None:  # an INSERT ... SELECT of one row returns it; seen only if that changes
        raise RuntimeError("the change row was not returned")
    return Change(int(row[0]), category, cad_id, kind, int(row[1]), row[2])


INSERT_MODEL = (
    "INSERT INTO models (category, cad_id, version, symmetry_classes, source, n_points,"
    " global_, global_shape, global_dtype, xyz, xyz_shape, xyz_dtype,"
    " local, local_shape, local_dtype)"
    " VALUES (%s, %s, %s, %s, %s, %s, %s, %s, %s, %s, %s, %s, %s, %s, %s)"
    " ON CONFLICT (category, cad_id) DO UPDATE SET version = excluded.version,"
    " symmetry_classes = excluded.symmetry_classes, source = excluded.source,"
    " n_points = excluded.n_points, global_ = excluded.global_,"
    " global_shape = excluded.global_shape, global_dtype = excluded.global_dtype,"
    " xyz = excluded.xyz, xyz_shape = excluded.xyz_shape, xyz_dtype = excluded.xyz_dtype,"
    " local = excluded.local, local_shape = excluded.local_shape,"
    " local_dtype = excluded.local_dtype, updated_at = now()"
)


def model_row(m: CadModel, version: int) -> tuple:
    """INSERT_MODEL's parameters for `m` at `version`."""
    g, x, f = codec.encode(m.global_), codec.encode(m.xyz), codec.encode(m.local)
    return (m.category, m.cad_id, version, m.symmetry_classes, m.source, len(m.xyz), *g, *x, *f)


def _write_model(conn: psycopg.Connection, m: CadModel, version: int) -> None:
    conn.execute(INSERT_MODEL, model_row(m, version))

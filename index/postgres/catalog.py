"""PostgresCatalog: the CAD catalog in a PostgreSQL database, read and written by many processes
on many hosts. Writes are in writes.py; this file holds the connection pool and the reads."""

from collections.abc import Callable, Iterable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from typing import TypeVar

import numpy as np
import psycopg
from psycopg import errors as pg_errors
from psycopg_pool import ConnectionPool

from index.model_cache import StaleModel, StoredArrays
from index.postgres import bulk, codec, writes
from index.postgres.errors import DatabaseUnavailable, ModelNotFound, UnknownCategory
from index.postgres.listen import Change, ChangeListener
from index.postgres.schema import migrate
from index.postgres.writes import CategoryHeader, DeleteResult, UpsertResult
from index.store import CadIndex, CadModel, CategoryData, CategoryIndex, IfMatch

IDEMPOTENCY_TTL_S = 24 * 3600.0  # longer than any client's retries of one request
# A write that PostgreSQL aborted to break a deadlock or a serialisation conflict is safe to run
# again from the start; the locking order in writes.py makes both rare.
_RETRIED = (pg_errors.DeadlockDetected, pg_errors.SerializationFailure)
_ATTEMPTS = 3
_MODEL_COLUMNS = (
    "category, cad_id, source, symmetry_classes, xyz, xyz_shape, xyz_dtype,"
    " local, local_shape, local_dtype, global_, global_shape, global_dtype, version"
)
# A model's record without its points and features (TOAST: those bytes are not read).
_RECORD_COLUMNS = (
    "category, cad_id, source, symmetry_classes, xyz_shape, local_shape,"
    " global_, global_shape, global_dtype, version"
)
_ARRAY_COLUMNS = "cad_id, version, xyz, xyz_shape, xyz_dtype, local, local_shape, local_dtype"
_CATEGORY_COLUMNS = "name, symmetry_classes, extractor, scale"
T = TypeVar("T")


@dataclass(frozen=True)
class CatalogSnapshot:
    """Every category as of one moment: the changes up to `seq` and none after."""

    seq: int
    categories: dict[str, CategoryData]

    def to_index(self) -> CadIndex:
        cats = {n: CategoryIndex(d) for n, d in sorted(self.categories.items())}
        return CadIndex(cats, self.seq)


@dataclass(frozen=True)
class CategoryDescriptors:
    """One category's retrieval part as of change `seq`: global_ (n, D) float32, row i is
    model cad_ids[i] at versions[i]; the points and features stay in the database."""

    category: str
    symmetry_classes: int
    extractor: dict
    scale: float
    cad_ids: tuple[str, ...]
    versions: np.ndarray  # (n,) int64
    global_: np.ndarray
    seq: int


# How long a request waits for a pooled connection before it is a 503: a pool whose server went
# away keeps trying to reconnect in the background, and a client would rather retry than hang.
WAIT_S = 3.0
# The pool's own reconnection backs off exponentially without a cap (1, 2, 4, ... s): after a
# minute's outage it would try again a minute later. Giving up after RECONNECT_S instead leaves
# the next request to open a connection at once, so a replica is back within about a request
# of the database.
RECONNECT_S = 2.0


@contextmanager
def connection(pool: ConnectionPool) -> Iterator[psycopg.Connection]:
    """A pooled connection; a database that cannot be reached, or that breaks the connection
    while it is used, raises DatabaseUnavailable (psycopg's OperationalError and InterfaceError:
    connection failures, shutdowns, cancelled queries, a pool timeout; its errors of class 40,
    deadlocks and serialisation failures, too, which _write retries first)."""
    try:
        with pool.connection() as conn:
            yield conn
    except (psycopg.OperationalError, psycopg.InterfaceError) as exc:
        raise DatabaseUnavailable(f"the catalog database is unavailable: {_reason(exc)}") from exc


def _reason(exc: Exception) -> str:
    first = str(exc).strip().splitlines()
    return f"{type(exc).__name__}: {first[0]}" if first else type(exc).__name__


def connect(url: str, *, max_connections: int = 4, timeout_s: float = WAIT_S) -> "PostgresCatalog":
    """A catalog on the database at `url` (postgresql://...), its schema migrated; a database
    that cannot be reached is a DatabaseUnavailable."""
    pool = ConnectionPool(
        url,
        min_size=1,
        max_size=max_connections,
        timeout=timeout_s,
        check=ConnectionPool.check_connection,  # drop connections a server restart broke
        reconnect_timeout=RECONNECT_S,
        open=True,
    )
    try:
        with connection(pool) as conn:
            migrate(conn)
    except BaseException:
        pool.close()  # else its worker threads outlive the failed connect
        raise
    return PostgresCatalog(pool, url)


class PostgresCatalog:
    """Reads and writes of the catalog; thread-safe (each call takes a pooled connection)."""

    def __init__(self, pool: ConnectionPool, url: str):
        self._pool = pool
        self.url = url
        self._sources: dict[str, PostgresArrays] = {}  # of the models lazy_model makes

    def close(self) -> None:
        self._pool.close()

    def __enter__(self) -> "PostgresCatalog":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def upsert_model(
        self,
        model: CadModel,
        *,
        symmetry_classes: int,
        extractor: dict,
        scale: float = 1.0,
        if_match: IfMatch | int = None,
        idempotency_key: str | None = None,
        request_hash: str | None = None,
        idempotency_ttl_s: float = IDEMPOTENCY_TTL_S,
    ) -> UpsertResult:
        """Add `model` to its category, or replace the model of that cad_id, in one transaction.

        A missing category is created with `symmetry_classes`, `extractor` and `scale`; an
        existing one keeps its own and must agree on extractor identity, feature sizes and scale
        (else CategoryMismatch, a ValueError). `if_match`: the version the model must be at, a
        set of versions, or "*" (it must exist): VersionMismatch if it is not, or is absent.
        `idempotency_key`: a replay of the same request returns the first result and writes
        nothing; other content under the same key is an IdempotencyConflict. The request is
        the model and its header, or `request_hash` when the caller hashes its own request
        (the HTTP answer's key, index/stores.py), kept `idempotency_ttl_s` seconds.
        """
        codec.check_model(model)
        header = CategoryHeader(
            symmetry_classes, extractor, scale, model.local.shape[1], model.global_.shape[0]
        )
        idempotency = None
        if idempotency_key is not None:
            request = request_hash or codec.request_hash(
                "upsert", model, symmetry_classes=symmetry_classes, extractor=extractor,
                scale=scale, if_match=if_match,
            )  # fmt: skip
            idempotency = (idempotency_key, request, idempotency_ttl_s)
        return self._write(lambda conn: writes.upsert(conn, model, header, if_match, idempotency))

    def delete_model(
        self, category: str, cad_id: str, if_match: IfMatch | int = None
    ) -> DeleteResult:
        """Remove one model (ModelNotFound if absent; VersionMismatch if `if_match` is not its
        version); removing a category's last model removes the category."""
        return self._write(lambda conn: writes.delete(conn, category, cad_id, if_match))

    def write_categories(
        self,
        categories: tuple[CategoryData, ...],
        *,
        clear: str,
        progress: Callable[[int], None] | None = None,
    ) -> bulk.BulkResult:
        """Write whole categories in one transaction (index/postgres/bulk.py): clear="named"
        replaces those categories and keeps the others, "all" replaces the whole catalog,
        "none" requires a catalog without models (CatalogNotEmpty). progress(n): after each
        batch of n models."""
        for data in categories:
            if not data.models:
                raise ValueError(f"category {data.category!r}: no models to write")
            ref = data.models[0]
            for m in data.models:
                codec.check_model(m)
                if (m.local.shape[1], m.global_.shape) != (ref.local.shape[1], ref.global_.shape):
                    raise ValueError(
                        f"model {m.cad_id!r}: features of other sizes than its category's"
                    )
        return self._write(
            lambda conn: bulk.write_categories(conn, categories, clear=clear, progress=progress)
        )

    def _connection(self):
        return connection(self._pool)

    def _write(self, body: Callable[[psycopg.Connection], T]) -> T:
        """body(conn) in one transaction, committed when it returns; run again on _RETRIED."""
        for attempt in range(_ATTEMPTS):
            try:
                with self._connection() as conn, conn.transaction():
                    return body(conn)
            except DatabaseUnavailable as exc:
                if attempt == _ATTEMPTS - 1 or not isinstance(exc.__cause__, _RETRIED):
                    raise
        raise AssertionError("unreachable")

    def load(self, lazy: bool = False, keep: object = None) -> CatalogSnapshot:
        """Every category with every model, as index.store's records, from one snapshot.
        lazy: the models' points and local features are not read; each model fetches its own
        when they are (`arrays_of`, through index/model_cache.py), and holds `keep` (the store
        to close once no model reads from it)."""
        sources: dict[str, PostgresArrays] = {}

        def record(row: tuple) -> CadModel:
            if not lazy:
                return _model(row)
            if row[0] not in sources:
                sources[row[0]] = PostgresArrays(self, row[0], keep)
            return _record(row, sources[row[0]])

        columns = _RECORD_COLUMNS if lazy else _MODEL_COLUMNS
        with self._connection() as conn:
            seq = _begin_snapshot(conn)
            heads = {r[0]: r for r in conn.execute(f"SELECT {_CATEGORY_COLUMNS} FROM categories")}
            by_category: dict[str, list[CadModel]] = {name: [] for name in heads}
            # A server-side cursor streams the rows instead of holding every result at once.
            with conn.cursor(name="corsair_load", binary=True) as cur:
                cur.itersize = 256 if not lazy else 4096
                cur.execute(f"SELECT {columns} FROM models ORDER BY category, cad_id")
                for row in cur:
                    by_category[row[0]].append(record(row))
        cats = {n: _category_data(heads[n], ms) for n, ms in sorted(by_category.items()) if ms}
        return CatalogSnapshot(seq, cats)

    def read_category(self, category: str) -> CategoryData:
        """One category with every model; UnknownCategory (a KeyError) if there is none such."""
        with self._connection() as conn:
            _begin_snapshot(conn)
            head = _category_row(conn, category)
            with conn.cursor(binary=True) as cur:
                cur.execute(
                    f"SELECT {_MODEL_COLUMNS} FROM models WHERE category = %s ORDER BY cad_id",
                    (category,),
                )
                return _category_data(head, [_model(r) for r in cur])

    def descriptors(self, category: str) -> CategoryDescriptors:
        """The cad_ids, versions and global descriptors of one category, for a replica that
        keeps only those in memory; UnknownCategory if there is none such."""
        with self._connection() as conn:
            seq = _begin_snapshot(conn)
            name, g, extractor, scale = _category_row(conn, category)
            with conn.cursor(binary=True) as cur:
                cur.execute(
                    "SELECT cad_id, version, global_, global_shape, global_dtype FROM models"
                    " WHERE category = %s ORDER BY cad_id",
                    (category,),
                )
                rows = cur.fetchall()
        ids = tuple(r[0] for r in rows)
        versions = np.array([r[1] for r in rows], dtype=np.int64)
        vectors = [codec.decode(r[2], r[3], r[4]) for r in rows]
        dim = vectors[0].shape[0] if vectors else 0
        matrix = np.stack(vectors) if vectors else np.zeros((0, dim), codec.DTYPE)
        return CategoryDescriptors(name, g, extractor, scale, ids, versions, matrix, seq)

    def model(self, category: str, cad_id: str) -> CadModel:
        """One model with its arrays, fetched now; ModelNotFound if absent."""
        with self._connection() as conn, conn.cursor(binary=True) as cur:
            cur.execute(
                f"SELECT {_MODEL_COLUMNS} FROM models WHERE category = %s AND cad_id = %s",
                (category, cad_id),
            )
            row = cur.fetchone()
        if row is None:
            raise ModelNotFound(f"cad_id {cad_id!r} is not in category {category!r}")
        return _model(row)

    def arrays_of(self, refs: list[StoredArrays], category: str) -> dict[str, tuple]:
        """{cad_id: (xyz, local)} of the models `refs` name, in one query; StaleModel when
        the database holds another version of one of them (replaced, or removed, since)."""
        ids = [r.cad_id for r in refs]
        with self._connection() as conn, conn.cursor(binary=True) as cur:
            cur.execute(
                f"SELECT {_ARRAY_COLUMNS} FROM models WHERE category = %s AND cad_id = ANY(%s)",
                (category, ids),
            )
            rows = {r[0]: r for r in cur}
        out = {}
        for ref in refs:
            row = rows.get(ref.cad_id)
            if row is None or int(row[1]) != ref.version:
                now = "is gone" if row is None else f"is at version {row[1]}"
                raise StaleModel(
                    f"model {ref.cad_id!r} of category {category!r} {now}, not {ref.version}"
                )
            # Copies: writable, as the folder store's, which the compiled kernels expect.
            out[ref.cad_id] = (codec.decode(*row[2:5]).copy(), codec.decode(*row[5:8]).copy())
        return out

    def lazy_model(self, model: CadModel) -> CadModel:
        """`model` (as stored, with its version) reading its arrays from here on, with the
        arrays it holds put in the cache: what an index keeps of a write or a fetched change."""
        if model.category not in self._sources:
            self._sources[model.category] = PostgresArrays(self, model.category)
        source = self._sources[model.category]
        ref = StoredArrays(source, model.cad_id, model.version, model.n_points, model.local_dim)
        xyz, local = (a if a.flags.writeable else a.copy() for a in model.arrays())
        ref.seed((xyz, local))
        return CadModel.in_store(
            model.cad_id, model.category, model.source, model.global_,
            model.symmetry_classes, model.version, ref,
        )  # fmt: skip

    def model_and_category(self, category: str, cad_id: str) -> tuple[CadModel, tuple] | None:
        """One model with its arrays and its category's (symmetry_classes, extractor, scale),
        from one snapshot, as they are now; None if the model is absent."""
        with self._connection() as conn:
            _begin_snapshot(conn)
            with conn.cursor(binary=True) as cur:
                cur.execute(
                    f"SELECT {_MODEL_COLUMNS} FROM models WHERE category = %s AND cad_id = %s",
                    (category, cad_id),
                )
                row = cur.fetchone()
            if row is None:
                return None
            _, g, extractor, scale = _category_row(conn, category)
        return _model(row), (g, extractor, scale)

    def category_header(self, category: str) -> tuple | None:
        """(symmetry_classes, extractor, scale) of `category`; None if there is none such."""
        with self._connection() as conn:
            row = conn.execute(
                "SELECT symmetry_classes, extractor, scale FROM categories WHERE name = %s",
                (category,),
            ).fetchone()
        return None if row is None else tuple(row)

    def categories_of(self, cad_id: str) -> list[str]:
        """The categories holding a model of that cad_id, by name."""
        with self._connection() as conn:
            rows = conn.execute(
                "SELECT category FROM models WHERE cad_id = %s ORDER BY category", (cad_id,)
            ).fetchall()
        return [r[0] for r in rows]

    def version(self, category: str, cad_id: str) -> int | None:
        """The model's current version, None if absent."""
        with self._connection() as conn:
            row = conn.execute(
                "SELECT version FROM models WHERE category = %s AND cad_id = %s",
                (category, cad_id),
            ).fetchone()
        return None if row is None else int(row[0])

    def changes_since(self, seq: int, limit: int = 10_000) -> list[Change]:
        """The changes after `seq`, oldest first, at most `limit` of them."""
        with self._connection() as conn:
            rows = conn.execute(
                "SELECT seq, category, cad_id, kind, version, at FROM changes"
                " WHERE seq > %s ORDER BY seq LIMIT %s",
                (seq, limit),
            ).fetchall()
        return [Change(*r) for r in rows]

    def last_seq(self) -> int:
        """The seq of the latest committed change; 0 when there is none."""
        with self._connection() as conn:
            return _last_seq(conn)

    def listen(self) -> ChangeListener:
        """A listener on the change feed, LISTENing from now on (its own connection)."""
        return ChangeListener(self.url)

    def purge_idempotency(self) -> int:
        """Forget idempotency keys past their expiry; returns how many."""
        with self._connection() as conn:
            return conn.execute("DELETE FROM idempotency WHERE expires_at < now()").rowcount


def _begin_snapshot(conn: psycopg.Connection) -> int:
    """Start a read-only transaction on one snapshot; returns the last seq it sees."""
    conn.execute("SET TRANSACTION ISOLATION LEVEL REPEATABLE READ, READ ONLY")
    return _last_seq(conn)


def _last_seq(conn: psycopg.Connection) -> int:
    row = conn.execute("SELECT coalesce(max(seq), 0) FROM changes").fetchone()
    return int(row[0]) if row else 0


def _category_row(conn: psycopg.Connection, category: str) -> tuple:
    row = conn.execute(
        f"SELECT {_CATEGORY_COLUMNS} FROM categories WHERE name = %s", (category,)
    ).fetchone()
    if row is None:
        raise UnknownCategory(f"category {category!r} is not in the catalog")
    return tuple(row)


def _category_data(head: tuple, models: Iterable[CadModel]) -> CategoryData:
    name, g, extractor, scale = head
    return CategoryData(name, g, extractor, tuple(models), scale)


def _record(row: tuple, arrays: "PostgresArrays") -> CadModel:
    """A model of a _RECORD_COLUMNS row, its arrays left in the database."""
    category, cad_id, source, g, xyz_shape, local_shape = row[:6]
    global_, version = codec.decode(*row[6:9]), int(row[9])
    ref = StoredArrays(arrays, cad_id, version, xyz_shape[0], local_shape[1])
    return CadModel.in_store(cad_id, category, source, global_, g, version, ref)


def _model(row: tuple) -> CadModel:
    category, cad_id, source, g = row[:4]
    xyz, local, global_ = (codec.decode(*row[i : i + 3]) for i in (4, 7, 10))
    return CadModel(cad_id, category, source, xyz, local, global_, g, int(row[13]))


class PostgresArrays:
    """One category's arrays in the database (an index/model_cache.ArraySource): a model's row
    read when its arrays are, at the version its index holds."""

    def __init__(self, catalog: PostgresCatalog, category: str, keep: object = None):
        self.catalog, self.category, self.keep = catalog, category, keep
        self.origin = f"{catalog.url}#{category}"

    def fetch(self, ref: StoredArrays) -> tuple[np.ndarray, np.ndarray]:
        return self.catalog.arrays_of([ref], self.category)[ref.cad_id]

    def fetch_many(self, refs: list[StoredArrays]) -> list[tuple[np.ndarray, np.ndarray]]:
        """The arrays of `refs`, in their order, in one query."""
        found = self.catalog.arrays_of(refs, self.category)
        return [found[ref.cad_id] for ref in refs]

"""One interface over the catalog's two stores, which the service reads and writes through:
`FolderStore` (an index folder, index/store.py) and `PostgresStore` (a PostgreSQL database,
index/postgres/). `open_store(location)` picks one: a `postgresql://` URL or a folder path.

Both give the same answers for the same writes: versions that grow with every write of a cad_id
and are never reused, If-Match checked in the store under its writers' lock (VersionMismatch),
KeyError for an absent model, ValueError for features that do not fit the category, and the
remembered answers of idempotent writes (`once`). They differ in what a write costs and in how a
replica learns of another's writes (`feed`):

- "poll": the folder store rewrites the whole category on each write and returns it
  (`Upserted.category`); replicas poll `signature()` (the manifest's bytes) and reload.
- "deltas": the PostgreSQL store writes one row in one transaction and returns the model alone;
  replicas LISTEN (`listen()`), catch up with `changes_since(seq)` and fetch each changed model
  (`model_and_category`), to apply it to their in-memory index as a delta.
"""

import base64
import json
import threading
import weakref
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Literal, Protocol

from index import store
from index.idempotency import Answer, AnswerStore, KeyReused
from index.store import MANIFEST, CadIndex, CadModel, CategoryData, IfMatch

POSTGRES_SCHEMES = ("postgresql://", "postgres://")


@dataclass(frozen=True)
class Upserted:
    model: CadModel  # as stored, with its version
    created: bool  # False: a model with that cad_id was replaced
    category_created: bool
    seq: int  # the write's seq in the catalog's change order
    category: CategoryData | None  # the whole category as written (folder); None: apply `model`


@dataclass(frozen=True)
class Deleted:
    category: str
    cad_id: str
    category_removed: bool  # it was the category's last model
    seq: int
    data: CategoryData | None  # the category as written (folder, unless removed); None: a delta


class CatalogStore(Protocol):
    """What the service needs of a catalog store (FolderStore, PostgresStore)."""

    location: str  # the folder or the URL, as configured
    feed: Literal["poll", "deltas"]

    def load(self) -> CadIndex:
        """Every category in memory, as of one write (`CadIndex.seq`)."""
        ...

    def upsert(
        self, model: CadModel, *, symmetry_classes: int, extractor: dict, scale: float,
        if_match: IfMatch,
    ) -> Upserted: ...  # fmt: skip

    def delete(self, category: str, cad_id: str, *, if_match: IfMatch) -> Deleted: ...

    def category_header(self, category: str) -> tuple[int, dict, float] | None:
        """(symmetry_classes, extractor, scale) of `category` as stored; None: none such."""
        ...

    def categories_of(self, cad_id: str) -> list[str]:
        """The categories that hold cad_id as stored now (which a replica's index may not show
        yet), by name."""
        ...

    def once(self, key: str, request: str, write: Callable[[], Answer]) -> tuple[Answer, bool]:
        """`write()`'s answer, remembered when a success, or the one remembered for `key` (and
        True: replayed) when it was first used for the same `request` hash; KeyReused when it
        was used for another request."""
        ...

    def close(self) -> None: ...


def is_postgres(location: str | Path) -> bool:
    return str(location).startswith(POSTGRES_SCHEMES)


def open_store(location: str | Path, *, ttl_s: float, max_keys: int) -> CatalogStore:
    """The store at `location`: a PostgresStore for a postgresql:// URL, else a FolderStore.
    ttl_s, max_keys: how long and how many idempotent answers are remembered."""
    if is_postgres(location):
        return PostgresStore(str(location), ttl_s=ttl_s, max_keys=max_keys)
    return FolderStore(Path(location), ttl_s=ttl_s, max_keys=max_keys)


def load_catalog(location: str | Path) -> CadIndex:
    """The whole catalog at `location` in memory, read once (the store is closed after)."""
    catalog = open_store(location, ttl_s=1.0, max_keys=1)
    if isinstance(catalog, PostgresStore):  # its models read their arrays through it
        return catalog.load_and_lend()
    try:
        return catalog.load()
    finally:
        catalog.close()


class FolderStore:
    """An index folder (index/store.py); answers in `<folder>/idempotency/` (a name without a
    ".", which index/store.py would take for a stale category folder)."""

    feed: Literal["poll", "deltas"] = "poll"

    def __init__(self, folder: Path, *, ttl_s: float, max_keys: int):
        self.folder = Path(folder)
        self.location = str(folder)
        self.answers = AnswerStore(self.folder / "idempotency", ttl_s=ttl_s, max_keys=max_keys)

    def load(self) -> CadIndex:
        return CadIndex.load(self.folder)

    def categories_of(self, cad_id: str) -> list[str]:
        held = []
        for name, entry in sorted(_manifest(self.folder)["categories"].items()):
            meta = json.loads((self.folder / entry["dir"] / "meta.json").read_text())
            if any(m["cad_id"] == cad_id for m in meta["models"]):
                held.append(name)
        return held

    def signature(self) -> bytes | None:
        """The manifest's bytes, which every write replaces; None when unreadable."""
        try:
            return (self.folder / MANIFEST).read_bytes()
        except OSError:
            return None

    def upsert(
        self, model: CadModel, *, symmetry_classes: int, extractor: dict, scale: float,
        if_match: IfMatch,
    ) -> Upserted:  # fmt: skip
        data, replaced = store.upsert_models(
            self.folder, model.category, (model,), symmetry_classes=symmetry_classes,
            extractor=extractor, scale=scale, if_match=if_match,
        )  # fmt: skip
        written = next(m for m in data.models if m.cad_id == model.cad_id)
        # A category is never empty: one that holds this model alone, not replaced, is new.
        category_created = not replaced and len(data.models) == 1
        return Upserted(written, not replaced, category_created, written.version, data)

    def delete(self, category: str, cad_id: str, *, if_match: IfMatch) -> Deleted:
        data = store.delete_model(self.folder, category, cad_id, if_match=if_match)
        seq = _manifest(self.folder).get("seq", 1)
        return Deleted(category, cad_id, data is None, seq, data)

    def category_header(self, category: str) -> tuple[int, dict, float] | None:
        entry = _manifest(self.folder)["categories"].get(category)
        if entry is None:
            return None
        meta = json.loads((self.folder / entry["dir"] / "meta.json").read_text())
        return meta["symmetry_classes"], meta["extractor"], meta.get("scale", 1.0)

    def once(self, key: str, request: str, write: Callable[[], Answer]) -> tuple[Answer, bool]:
        return self.answers.run(key, request, write)

    def close(self) -> None:
        pass


def _manifest(folder: Path) -> dict:
    try:
        return store.read_manifest(folder)
    except FileNotFoundError:
        return {"categories": {}}


class PostgresStore:
    """A PostgreSQL catalog (index/postgres/): one transaction per write, O(1) in the catalog.

    Remembered answers live in the catalog's `idempotency` table, under the key prefixed with
    ANSWER_PREFIX. `once` inserts the key's row in a transaction that it keeps open while the
    write runs (on another connection), so a second request with the same key, on any replica,
    waits on that row and then replays the answer; an error rolls the row back and leaves the
    key free. The write itself claims the key too, under WRITE_PREFIX, in its own transaction
    (index/postgres/writes.py): a process that dies after the write commits and before the
    answer does leaves that claim, and the retry finds it and writes nothing. Keys expire
    `ttl_s` after their first use; beyond `max_keys` answers the oldest are forgotten first,
    checked every PRUNE_EVERY writes of a replica (a soft bound)."""

    feed: Literal["poll", "deltas"] = "deltas"
    ANSWER_PREFIX = "http-answer:"
    WRITE_PREFIX = "http-write:"
    PRUNE_EVERY = 32

    def __init__(self, url: str, *, ttl_s: float, max_keys: int):
        from psycopg_pool import ConnectionPool

        from index.postgres import connect
        from index.postgres.catalog import RECONNECT_S, WAIT_S

        self.location = url
        self.ttl_s = ttl_s
        self.max_keys = max_keys
        self.catalog = connect(url, max_connections=8)
        # Its own pool: each `once` holds a connection while its write takes another.
        self._answers = ConnectionPool(
            url, min_size=0, max_size=4, timeout=WAIT_S, open=True,
            check=ConnectionPool.check_connection, reconnect_timeout=RECONNECT_S,
        )  # fmt: skip
        # The idempotency key of the write `once` runs in this thread, for upsert to claim.
        self._writing = threading.local()
        self._writes = 0

    def load(self) -> CadIndex:
        """Every model's record and descriptor; their arrays are read when used (through
        index/model_cache.py), from this store while it is open."""
        return self.catalog.load(lazy=True).to_index()

    def load_and_lend(self) -> CadIndex:
        """load(), with this store closed once no model of the index reads from it."""
        return self.catalog.load(lazy=True, keep=_Lease(self)).to_index()

    def upsert(
        self, model: CadModel, *, symmetry_classes: int, extractor: dict, scale: float,
        if_match: IfMatch,
    ) -> Upserted:  # fmt: skip
        key, request = getattr(self._writing, "key", None) or (None, None)
        r = self.catalog.upsert_model(
            model, symmetry_classes=symmetry_classes, extractor=extractor, scale=scale,
            if_match=if_match, idempotency_key=key, request_hash=request,
            idempotency_ttl_s=self.ttl_s,
        )  # fmt: skip
        written = self.catalog.lazy_model(model.with_version(r.version))
        return Upserted(written, r.created, r.category_created, r.seq, None)

    def delete(self, category: str, cad_id: str, *, if_match: IfMatch) -> Deleted:
        r = self.catalog.delete_model(category, cad_id, if_match=if_match)
        return Deleted(category, cad_id, r.category_removed, r.seq, None)

    def category_header(self, category: str) -> tuple[int, dict, float] | None:
        return self.catalog.category_header(category)

    def categories_of(self, cad_id: str) -> list[str]:
        """The categories that hold cad_id now."""
        return self.catalog.categories_of(cad_id)

    # The change feed (feed = "deltas").
    def changes_since(self, seq: int, limit: int = 10_000):
        return self.catalog.changes_since(seq, limit)

    def listen(self):
        return self.catalog.listen()

    def model_and_category(self, category: str, cad_id: str):
        """The model as it is now (its arrays in the cache, read from here when evicted) and
        its category's header; None if absent."""
        found = self.catalog.model_and_category(category, cad_id)
        if found is None:
            return None
        return self.catalog.lazy_model(found[0]), found[1]

    def once(self, key: str, request: str, write: Callable[[], Answer]) -> tuple[Answer, bool]:
        from psycopg.types.json import Jsonb

        from index.postgres.catalog import connection

        name = self.ANSWER_PREFIX + key
        with connection(self._answers) as conn, conn.transaction() as tx:
            conn.execute("DELETE FROM idempotency WHERE key = %s AND expires_at < now()", (name,))
            taken = conn.execute(
                "INSERT INTO idempotency (key, request_hash, expires_at)"
                " VALUES (%s, %s, now() + make_interval(secs => %s))"
                " ON CONFLICT (key) DO NOTHING RETURNING key",
                (name, request, self.ttl_s),
            ).fetchone()  # waits for a first use of the key that has not committed yet
            if taken is None:
                row = conn.execute(
                    "SELECT request_hash, result FROM idempotency WHERE key = %s", (name,)
                ).fetchone()
                if row is not None and row[0] == request and row[1] is not None:
                    found = row[1] if isinstance(row[1], dict) else json.loads(row[1])
                    body = base64.b64decode(found["body"])
                    return Answer(found["status"], body, found["headers"]), True
                if row is not None and row[0] != request:
                    raise KeyReused(key)
                # else: expired and purged by another writer meanwhile; write without a key
            self._writing.key = (self.WRITE_PREFIX + key, request) if taken else None
            try:
                answer = write()
            finally:
                self._writing.key = None
            if taken is None or not 200 <= answer.status < 300:
                tx.force_rollback = True  # leave the key free for a retry
                return answer, False
            record = {
                "status": answer.status,
                "headers": answer.headers,
                "body": base64.b64encode(answer.body).decode(),
            }
            conn.execute("UPDATE idempotency SET result = %s WHERE key = %s", (Jsonb(record), name))
            self._writes += 1
            if self._writes % self.PRUNE_EVERY == 0:
                self._prune(conn)
        return answer, False

    def _prune(self, conn) -> None:
        """Forget expired keys, then the oldest answers beyond max_keys with their writes'
        claims (the expiry orders them: every key lives ttl_s)."""
        conn.execute("DELETE FROM idempotency WHERE expires_at < now()")
        conn.execute(
            "DELETE FROM idempotency WHERE key IN ("
            " SELECT key FROM idempotency WHERE starts_with(key, %s)"
            " ORDER BY expires_at DESC OFFSET %s)"
            " OR key IN ("
            " SELECT %s || substr(key, %s) FROM idempotency WHERE starts_with(key, %s)"
            " ORDER BY expires_at DESC OFFSET %s)",
            (self.ANSWER_PREFIX, self.max_keys, self.WRITE_PREFIX, len(self.ANSWER_PREFIX) + 1,
             self.ANSWER_PREFIX, self.max_keys),
        )  # fmt: skip

    def close(self) -> None:
        self._answers.close()
        self.catalog.close()


class _Lease:
    """Closes `store` when collected: the index that load_and_lend gave holds it through its
    models. Closed from another thread (a pool cannot close from its own worker threads)."""

    def __init__(self, store: "PostgresStore"):
        weakref.finalize(self, _close_soon, store)


def _close_soon(store: "PostgresStore") -> None:
    threading.Thread(target=store.close, name="corsair-store-close", daemon=True).start()

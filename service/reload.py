"""Keeping a replica's in-memory index in step with the catalog that other replicas write to.

- Folder store (feed "poll"): writes are atomic (a new category folder, then an os.replace of
  manifest.json), so a changed manifest is the signal: `IndexWatcher` compares its bytes every
  interval and swaps in a freshly loaded index.
- PostgreSQL (feed "deltas"): `ChangeFollower` LISTENs on the change feed
  (index/postgres/listen.py) in a thread, catches up with changes_since(its last seq) on start
  and after every reconnect, fetches each changed model and applies it with `Deltas`: the
  changed category is replaced by a copy with that model added or removed, the others are kept.

Either way an index is never changed in place: requests in flight keep the index they started
with (Pipeline.swap_index), and every swap happens under pipeline.write_lock, which the library
holds from its write to its own swap.
"""

import asyncio
import logging
import threading
import time
from collections.abc import Callable
from pathlib import Path

from starlette.concurrency import run_in_threadpool

from index.store import CadIndex, CadModel, CategoryData, CategoryIndex
from index.stores import FolderStore
from service.pipeline import Pipeline

log = logging.getLogger(__name__)

Header = tuple[int, dict, float]  # a category's (symmetry_classes, extractor, scale)


class Deltas:
    """Applies single-model changes to pipeline.index, each at most once and in any order.

    A change carries its seq (an upsert's is the model's version). The last seq applied per
    (category, cad_id) is kept, and an older change of that model is skipped: the library's own
    write and the feed's notice of it, or a model fetched at a newer version than its notice,
    never apply twice or go back in time."""

    def __init__(self, pipeline: Pipeline):
        self.pipeline = pipeline
        self._applied: dict[tuple[str, str], int] = {}

    def upserted(self, model: CadModel, seq: int, header: Callable[[], Header | None]) -> bool:
        """Serve `model` (at version seq); `header()` gives a category new to this replica its
        G, extractor and scale (None: it is gone). True when the index changed."""
        with self.pipeline.write_lock:
            if not self._newer(model.category, model.cad_id, seq):
                return False
            cat = self.pipeline.index.categories.get(model.category)
            if cat is not None:
                self.swap(model.category, cat.with_model(model))
                return True
            found = header()
            if found is None:
                return False
            g, extractor, scale = found
            data = CategoryData(model.category, g, extractor, (model,), scale)
            self.swap(model.category, CategoryIndex(data))
            return True

    def deleted(self, category: str, cad_id: str, seq: int) -> bool:
        """Stop serving the model (its category too, with its last model)."""
        with self.pipeline.write_lock:
            if not self._newer(category, cad_id, seq):
                return False
            cat = self.pipeline.index.categories.get(category)
            if cat is None or cad_id not in cat:
                return False
            self.swap(category, cat.without(cad_id))
            return True

    def reset(self, index: CadIndex) -> None:
        """Serve `index`, a full load, and forget what was applied (the caller holds the lock)."""
        self._applied.clear()
        self.pipeline.swap_index(index)

    def swap(self, category: str, cat: CategoryIndex | None) -> None:
        """Serve a new CadIndex with `category` replaced (or removed, when cat is None)."""
        with self.pipeline.write_lock:
            old = self.pipeline.index
            cats = {k: v for k, v in old.categories.items() if k != category}
            if cat is not None:
                cats[category] = cat
            self.pipeline.swap_index(CadIndex(dict(sorted(cats.items())), old.seq))

    def applied(self, category: str, cad_id: str) -> int:
        """The seq of the model's last change applied here; 0: none."""
        return self._applied.get((category, cad_id), 0)

    def _newer(self, category: str, cad_id: str, seq: int) -> bool:
        key = (category, cad_id)
        if seq <= self._applied.get(key, 0):
            return False
        self._applied[key] = seq
        return True


class IndexWatcher:
    """Polls a folder store's manifest and reloads the whole index when it changed."""

    def __init__(self, pipeline: Pipeline, store: FolderStore | Path | str, interval_s: float):
        self.pipeline = pipeline
        self.store = store if isinstance(store, FolderStore) else FolderStore(
            Path(store), ttl_s=1.0, max_keys=1
        )  # fmt: skip
        self.interval_s = interval_s
        self._seen = self.store.signature()  # the manifest as it was when the pipeline was built

    def check(self) -> bool:
        """Reload if the manifest changed since the last look; True when it swapped an index."""
        signature = self.store.signature()
        if signature is None or signature == self._seen:
            return False
        index = self.store.load()
        with self.pipeline.write_lock:
            # A write in this process may have landed while we loaded: then this index is
            # already stale; the next tick loads the newer one.
            if self.store.signature() != signature:
                return False
            self.pipeline.swap_index(index)
        self._seen = signature
        counts = {name: len(cat) for name, cat in index.categories.items()}
        log.info("index reloaded from %s: %s", self.store.location, counts)
        return True

    async def run(self) -> None:
        """Poll until cancelled. A failed load (a writer mid-way on another machine, a bad
        manifest) is logged and retried at the next tick; the current index keeps serving."""
        while True:
            await asyncio.sleep(self.interval_s)
            try:
                await run_in_threadpool(self.check)
            except Exception as exc:  # noqa: BLE001 - keep serving the old index, say why
                log.warning("index reload from %s failed, retrying: %s", self.store.location, exc)


class ChangeFollower:
    """Follows a PostgreSQL store's change feed in a thread and applies it with `deltas`.

    `seen` is the last seq taken from the feed (start: the seq the served index was loaded at).
    Each (re)connect LISTENs first, then catches up with changes_since(seen), so no change is
    missed between the two; notifications at or below `seen` are skipped. A lost connection is
    logged and retried every `retry_s`; the current index keeps serving meanwhile. More than
    FULL_RELOAD changes behind, it reloads the whole catalog instead."""

    FULL_RELOAD = 10_000

    def __init__(self, store, deltas: Deltas, seen: int, retry_s: float = 1.0):
        self.store = store
        self.deltas = deltas
        self.seen = seen
        self.retry_s = retry_s
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.connected = threading.Event()  # set while LISTENing and caught up

    def start(self) -> "ChangeFollower":
        self._thread = threading.Thread(target=self._run, name="corsair-catalog-feed", daemon=True)
        self._thread.start()
        return self

    def stop(self, timeout_s: float = 5.0) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout_s)

    def catch_up(self) -> int:
        """Apply every change after `seen`; returns how many were read."""
        read = 0
        while not self._stop.is_set():
            changes = self.store.changes_since(self.seen, self.FULL_RELOAD)
            if len(changes) >= self.FULL_RELOAD:
                self._reload()
                return read + len(changes)
            for change in changes:
                self.apply(change)
            read += len(changes)
            if not changes:
                return read
        return read

    def apply(self, change) -> None:
        """One change of the feed, applied as a delta (a change at or below `seen`: skipped)."""
        if change.seq <= self.seen:
            return
        if change.kind == "delete":
            self.deltas.deleted(change.category, change.cad_id, change.seq)
        elif self.deltas.applied(change.category, change.cad_id) < change.seq:  # not our own
            found = self.store.model_and_category(change.category, change.cad_id)
            if found is not None:  # else deleted since: its delete follows
                model, header = found
                self.deltas.upserted(model, model.version, lambda: header)
        self.seen = change.seq

    def _reload(self) -> None:
        index = self.store.load()
        with self.deltas.pipeline.write_lock:
            self.deltas.reset(index)
            self.seen = index.seq
        log.info("catalog reloaded from its database at seq %d", index.seq)

    def _run(self) -> None:
        lost_at = None  # when the feed was lost; None while connected
        while not self._stop.is_set():
            try:
                with self.store.listen() as listener:
                    self.catch_up()
                    self.connected.set()
                    if lost_at is not None:
                        log.info("catalog change feed back after %.1f s, caught up to seq %d",
                                 time.monotonic() - lost_at, self.seen)  # fmt: skip
                        lost_at = None
                    while not self._stop.is_set():
                        for change in listener.changes(timeout=0.5):
                            self.apply(change)
                            if self._stop.is_set():
                                break
            except Exception as exc:  # noqa: BLE001 - keep serving the old index, say why
                self.connected.clear()
                if self._stop.is_set():
                    break
                if lost_at is None:  # once per outage, not once per try
                    log.warning("catalog change feed lost, reconnecting every %.1f s: %s",
                                self.retry_s, exc)  # fmt: skip
                    lost_at = time.monotonic()
                self._stop.wait(self.retry_s)
        self.connected.clear()

"""Index hot-reload: every replica serving one index folder picks up what another one wrote.

Writes are atomic (a new category folder, then an os.replace of manifest.json), so a changed
manifest is the signal: the watcher compares its bytes every interval and swaps in a freshly
loaded index. Requests in flight keep the index they started with.
"""

import asyncio
import logging
from pathlib import Path

from starlette.concurrency import run_in_threadpool

from index.store import MANIFEST, CadIndex
from service.pipeline import Pipeline

log = logging.getLogger(__name__)


class IndexWatcher:
    def __init__(self, pipeline: Pipeline, index_dir: Path, interval_s: float):
        self.pipeline = pipeline
        self.index_dir = Path(index_dir)
        self.interval_s = interval_s
        self._seen = self._signature()  # the manifest as it was when the pipeline was built

    def _signature(self) -> bytes | None:
        try:
            return (self.index_dir / MANIFEST).read_bytes()
        except OSError:
            return None

    def check(self) -> bool:
        """Reload if the manifest changed since the last look; True when it swapped an index."""
        signature = self._signature()
        if signature is None or signature == self._seen:
            return False
        index = CadIndex.load(self.index_dir)
        with self.pipeline.write_lock:
            # A write in this process may have landed while we loaded: then this index is
            # already stale; the next tick loads the newer one.
            if self._signature() != signature:
                return False
            self.pipeline.swap_index(index)
        self._seen = signature
        counts = {name: len(cat) for name, cat in index.categories.items()}
        log.info("index reloaded from %s: %s", self.index_dir, counts)
        return True

    async def run(self) -> None:
        """Poll until cancelled. A failed load (a writer mid-way on another machine, a bad
        manifest) is logged and retried at the next tick; the current index keeps serving."""
        while True:
            await asyncio.sleep(self.interval_s)
            try:
                await run_in_threadpool(self.check)
            except Exception as exc:  # noqa: BLE001 - keep serving the old index, say why
                log.warning("index reload from %s failed, retrying: %s", self.index_dir, exc)

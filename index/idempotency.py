"""Remembered answers of idempotent writes (the HTTP Idempotency-Key of POST /models), kept
beside the catalog they write to, so that they survive a restart and every replica sharing the
folder sees them.

One file per key, `<folder>/<sha256 of the key>.json`: the hash of the request that first used
the key, when, and its answer (status, headers, body bytes), written atomically
(index/durable.py). `run` holds a lock on the key (one of 256 flock stripes, so this process's
threads and other processes on this host wait for each other) from the look-up until the
answer is remembered: a second request with a key whose first is still running waits for it and
then gets its answer, instead of writing twice.

Only successes (2xx) are remembered: an error leaves the key free, so a retry after a 5xx or a
503 runs the write. Keys expire `ttl_s` after their first use, and at most `max_keys` are kept
(the oldest are forgotten first): a retry that comes later than that runs the write again.
"""

import base64
import fcntl
import hashlib
import json
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path

from index.durable import write_json_atomic

STRIPES = 256


@dataclass(frozen=True)
class Answer:
    """An HTTP answer as it was sent: status, the headers to send again, the body's bytes."""

    status: int
    body: bytes
    headers: dict[str, str] = field(default_factory=dict)


class KeyReused(Exception):
    """The key was first used for a request with other content."""

    def __init__(self, key: str):
        self.key = key
        shown = key if len(key) <= 40 else key[:40] + "..."
        super().__init__(f"Idempotency-Key {shown!r} was already used for a different request")


class AnswerStore:
    """The remembered answers of one folder (created on first use)."""

    def __init__(self, folder: Path | str, *, ttl_s: float, max_keys: int):
        self.folder = Path(folder)
        self.ttl_s = ttl_s
        self.max_keys = max_keys

    def run(self, key: str, request: str, write: Callable[[], Answer]) -> tuple[Answer, bool]:
        """The answer of `write()` for the first use of `key`, remembered when a success;
        the remembered one (and True: replayed) when `key` was used before for the same
        `request` (a hash of its content); KeyReused when it was used for another request."""
        name = hashlib.sha256(key.encode()).hexdigest()
        with self._locked(name):
            found = self._read(name)
            if found is not None:
                if found["request"] != request:
                    raise KeyReused(key)
                body = base64.b64decode(found["body"])
                return Answer(found["status"], body, found["headers"]), True
            answer = write()
            if 200 <= answer.status < 300:
                self._remember(name, request, answer)
            return answer, False

    @contextmanager
    def _locked(self, name: str) -> Iterator[None]:
        self.folder.mkdir(parents=True, exist_ok=True)
        stripe = int(name[:2], 16) % STRIPES
        # Append mode: opening never truncates, so a look-up changes no file's mtime.
        with open(self.folder / f"{stripe:02x}.lock", "a") as lock:
            fcntl.flock(lock, fcntl.LOCK_EX)
            try:
                yield
            finally:
                fcntl.flock(lock, fcntl.LOCK_UN)

    def _read(self, name: str) -> dict | None:
        path = self.folder / f"{name}.json"
        try:
            record = json.loads(path.read_bytes())
        except FileNotFoundError:
            return None
        if record["at"] + self.ttl_s < time.time():
            path.unlink(missing_ok=True)
            return None
        return record

    def _remember(self, name: str, request: str, answer: Answer) -> None:
        record = {
            "request": request,
            "at": time.time(),
            "status": answer.status,
            "headers": answer.headers,
            "body": base64.b64encode(answer.body).decode(),
        }
        write_json_atomic(self.folder / f"{name}.json", record)
        self._prune()

    def _prune(self) -> None:
        """Forget keys past their time, then the oldest beyond max_keys (by file mtime)."""
        now = time.time()
        aged = []
        for path in self.folder.glob("*.json"):
            try:
                mtime = path.stat().st_mtime
            except FileNotFoundError:  # another process pruned it
                continue
            if mtime + self.ttl_s < now:
                path.unlink(missing_ok=True)
            else:
                aged.append((mtime, path))
        aged.sort()
        for _, path in aged[: max(len(aged) - self.max_keys, 0)]:
            path.unlink(missing_ok=True)

"""The change feed: every committed write NOTIFYs CHANNEL with its `changes` row, as JSON.

A notification is a hint that arrives after the commit, never before; a listener that was
disconnected misses those sent meanwhile, so a replica catches up with changes_since(its last
seq) after every (re)connect and then applies notifications whose seq is newer.
"""

import json
from collections.abc import Iterator
from dataclasses import asdict, dataclass
from datetime import datetime

import psycopg
from psycopg import sql

CHANNEL = "corsair_catalog_changes"


@dataclass(frozen=True)
class Change:
    """One committed write: `version` is the model's version it wrote, or the one it deleted."""

    seq: int
    category: str
    cad_id: str
    kind: str  # "upsert" or "delete"
    version: int
    at: datetime


def notify(conn: psycopg.Connection, change: Change) -> None:
    """Queue the notification of `change`; PostgreSQL sends it when the transaction commits."""
    conn.execute("SELECT pg_notify(%s, %s)", (CHANNEL, payload(change)))


def payload(change: Change) -> str:
    return json.dumps({**asdict(change), "at": change.at.isoformat()})


def parse(payload: str) -> Change:
    fields = json.loads(payload)
    return Change(**{**fields, "at": datetime.fromisoformat(fields["at"])})


class ChangeListener:
    """A connection LISTENing on CHANNEL from construction on: no change committed after it was
    made is missed while it stays connected. Use as a context manager, or close() it."""

    def __init__(self, url: str):
        self._conn = psycopg.connect(url, autocommit=True)
        self._conn.execute(sql.SQL("LISTEN {}").format(sql.Identifier(CHANNEL)))

    def changes(self, timeout: float | None = None) -> Iterator[Change]:
        """Changes as they are notified, until `timeout` seconds have passed (None: forever)."""
        for notification in self._conn.notifies(timeout=timeout):
            yield parse(notification.payload)

    def close(self) -> None:
        self._conn.close()

    def __enter__(self) -> "ChangeListener":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

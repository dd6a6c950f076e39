"""What the PostgreSQL catalog raises, one class per answer the API gives.

DatabaseUnavailable is the 503 of a database that is down or restarting; VersionMismatch is the
412 of an If-Match; IdempotencyConflict the 409 (or 422) of a reused
Idempotency-Key; CategoryMismatch subclasses ValueError and ModelNotFound / UnknownCategory
subclass KeyError, as index.store raises for the same cases, so callers written for the folder
store map them the same way.
"""

from index import store


class CatalogError(Exception):
    """Base of the catalog's own errors."""


class VersionMismatch(CatalogError, store.VersionMismatch):
    """The model's current version is not the one the writer said it changes (If-Match).
    An index.store.VersionMismatch, whose `current` is `actual` here."""

    def __init__(self, category: str, cad_id: str, expected: object, actual: int | None):
        self.category, self.cad_id = category, cad_id
        self.expected, self.actual, self.current = expected, actual, actual
        now = "is absent" if actual is None else f"is at version {actual}"
        wanted = f"version {expected}" if isinstance(expected, int) else f"If-Match {expected!r}"
        Exception.__init__(self, f"model {cad_id!r} of category {category!r} {now}, not {wanted}")


class DatabaseUnavailable(CatalogError, store.CatalogUnavailable):
    """The database did not answer: a connection could not be had in time, or it broke (the
    server shut down, restarted, or cancelled the query). The psycopg error is its __cause__."""


class IdempotencyConflict(CatalogError):
    """An idempotency key already used for a request with other content."""

    def __init__(self, key: str):
        self.key = key
        super().__init__(f"idempotency key {key!r} was already used for a different request")


class CategoryMismatch(CatalogError, ValueError):
    """Models whose features or scale cannot be compared with those of their category."""


class UnknownCategory(CatalogError, KeyError):
    """No category of that name."""

    def __str__(self) -> str:  # KeyError's own str() quotes the message
        return str(self.args[0])


class ModelNotFound(CatalogError, KeyError):
    """No model of that cad_id in that category."""

    def __str__(self) -> str:
        return str(self.args[0])

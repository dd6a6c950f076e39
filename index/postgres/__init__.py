"""The CAD catalog in PostgreSQL, the system of record when the catalog outgrows one machine.

The service serves it through index/stores.py's PostgresStore when CORSAIR_CATALOG__URL is a
postgresql:// URL. `connect(url)` gives a PostgresCatalog: writes of one model at a
time (O(1) in the catalog size, versioned, with If-Match and idempotency keys), reads as
index.store's records (`load`, `read_category`), or the descriptors alone with arrays fetched on
demand (`descriptors`, `model`), and a change feed (`changes_since`, `listen`: NOTIFY on CHANNEL).
"""

from index.postgres.bulk import BulkResult, CatalogNotEmpty
from index.postgres.catalog import (
    IDEMPOTENCY_TTL_S,
    CatalogSnapshot,
    CategoryDescriptors,
    PostgresCatalog,
    connect,
)
from index.postgres.errors import (
    CatalogError,
    CategoryMismatch,
    IdempotencyConflict,
    ModelNotFound,
    UnknownCategory,
    VersionMismatch,
)
from index.postgres.listen import CHANNEL, Change, ChangeListener
from index.postgres.schema import SCHEMA_VERSION
from index.postgres.writes import DeleteResult, UpsertResult

__all__ = [
    "CHANNEL",
    "IDEMPOTENCY_TTL_S",
    "SCHEMA_VERSION",
    "BulkResult",
    "CatalogError",
    "CatalogNotEmpty",
    "CatalogSnapshot",
    "CategoryDescriptors",
    "CategoryMismatch",
    "Change",
    "ChangeListener",
    "DeleteResult",
    "IdempotencyConflict",
    "ModelNotFound",
    "PostgresCatalog",
    "UnknownCategory",
    "UpsertResult",
    "VersionMismatch",
    "connect",
]

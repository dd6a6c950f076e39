"""The catalog's tables, created and migrated by the store itself.

`schema_version` holds one row per migration applied; `migrate` applies the missing ones in one
transaction under an advisory lock, so replicas starting together never race on the DDL.

- categories: one row per category; what its models must agree on (extractor identity, feature
  sizes, scale) and its G.
- models: one row per model, keyed (category, cad_id). The global descriptor (a few hundred
  bytes) stays in the row, so reading every descriptor never touches the points and local
  features, which PostgreSQL keeps out of line (TOAST) and uncompressed: float noise does not
  compress and trying costs CPU on every write.
- changes: one row per committed write, numbered by `seq` in commit order (see writes.py).
- idempotency: the first result of each idempotency key and a hash of its request.
"""

import psycopg

# Keys of PostgreSQL advisory locks, one per purpose; any two distinct bigints would do.
MIGRATION_LOCK = 0x636F_7273_0001

_V1 = (
    """
    CREATE TABLE categories (
        name text PRIMARY KEY,
        scale double precision NOT NULL,
        extractor jsonb NOT NULL,
        symmetry_classes integer NOT NULL,
        local_channels integer NOT NULL,
        global_dim integer NOT NULL,
        created_at timestamptz NOT NULL DEFAULT now(),
        updated_at timestamptz NOT NULL DEFAULT now()
    )
    """,
    """
    CREATE TABLE models (
        category text NOT NULL REFERENCES categories (name),
        cad_id text NOT NULL,
        version bigint NOT NULL,
        symmetry_classes integer,
        source text NOT NULL,
        n_points integer NOT NULL,
        global_ bytea NOT NULL,
        global_shape integer[] NOT NULL,
        global_dtype text NOT NULL,
        xyz bytea NOT NULL,
        xyz_shape integer[] NOT NULL,
        xyz_dtype text NOT NULL,
        local bytea NOT NULL,
        local_shape integer[] NOT NULL,
        local_dtype text NOT NULL,
        created_at timestamptz NOT NULL DEFAULT now(),
        updated_at timestamptz NOT NULL DEFAULT now(),
        PRIMARY KEY (category, cad_id)
    )
    """,
    "ALTER TABLE models ALTER COLUMN xyz SET STORAGE EXTERNAL",
    "ALTER TABLE models ALTER COLUMN local SET STORAGE EXTERNAL",
    """
    CREATE TABLE changes (
        seq bigserial PRIMARY KEY,
        category text NOT NULL,
        cad_id text NOT NULL,
        kind text NOT NULL CHECK (kind IN ('upsert', 'delete')),
        version bigint NOT NULL,
        at timestamptz NOT NULL DEFAULT now()
    )
    """,
    """
    CREATE TABLE idempotency (
        key text PRIMARY KEY,
        request_hash text NOT NULL,
        result jsonb,
        created_at timestamptz NOT NULL DEFAULT now(),
        expires_at timestamptz NOT NULL
    )
    """,
    "CREATE INDEX idempotency_expires_at ON idempotency (expires_at)",
)

# A model found by cad_id alone (a DELETE /models/{cad_id} without ?category=).
_V2 = ("CREATE INDEX models_cad_id ON models (cad_id)",)

# MIGRATIONS[i] takes the schema from version i to i + 1; append, never edit a shipped one.
MIGRATIONS: tuple[tuple[str, ...], ...] = (_V1, _V2)
SCHEMA_VERSION = len(MIGRATIONS)


def migrate(conn: psycopg.Connection) -> int:
    """Bring the database's schema to SCHEMA_VERSION; returns the version it was at."""
    with conn.transaction():
        conn.execute("SELECT pg_advisory_xact_lock(%s)", (MIGRATION_LOCK,))
        conn.execute(
            "CREATE TABLE IF NOT EXISTS schema_version ("
            " version integer PRIMARY KEY, applied_at timestamptz NOT NULL DEFAULT now())"
        )
        row = conn.execute("SELECT coalesce(max(version), 0) FROM schema_version").fetchone()
        current = int(row[0]) if row else 0
        if current > SCHEMA_VERSION:
            raise RuntimeError(
                f"the catalog database is at schema version {current}, newer than this "
                f"corsair's {SCHEMA_VERSION}: upgrade corsair"
            )
        for version in range(current + 1, SCHEMA_VERSION + 1):
            for statement in MIGRATIONS[version - 1]:
                conn.execute(statement)
            conn.execute("INSERT INTO schema_version (version) VALUES (%s)", (version,))
    return current

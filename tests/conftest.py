"""Shared fixtures: a small generated CAD index, built once per test session."""

import glob
import os
import pwd
import shutil
import socket
import subprocess
import tempfile
import uuid
from collections.abc import Iterator
from pathlib import Path

import psycopg
import pytest

from index.store import write_category
from model.demo import build_generated
from service.features.classical import ClassicalExtractor
from service.settings import Settings

SHAPENET = Path(__file__).resolve().parents[2] / "shared" / "data" / "shapenet_pc15k"
SMALL_INDEX_SIZE = 8  # models per category
PER_CATEGORY_SIZE = 4  # models per category of the per-category-features index

# The test catalogs hold classical features; the shipped per-category models (model/artifacts/)
# would serve chair and table and refuse them. Set before any Settings() is made, and inherited
# by the servers the tests start; a test that wants learned models names them.
os.environ["CORSAIR_FEATURES__MODELS"] = "{}"


@pytest.fixture(scope="session")
def small_index(tmp_path_factory) -> Path:
    """An index folder with SMALL_INDEX_SIZE generated chairs and tables (seeds 0..7)."""
    out = tmp_path_factory.mktemp("index")
    extractor = ClassicalExtractor()
    for category, g in (("chair", 2), ("table", 4)):
        data = build_generated(category, SMALL_INDEX_SIZE, extractor, g, seed=0, progress=False)
        write_category(out, data)
    return out


@pytest.fixture(scope="session")
def settings(small_index) -> Settings:
    return Settings(index_dir=small_index, limits={"min_points": 32, "max_points": 20_000})


@pytest.fixture(scope="session")
def chair_model(tmp_path_factory) -> Path:
    """An untrained small encoder exported as chair.onnx (export needs torch; serving does not)."""
    pytest.importorskip("torch")
    from model.encoder.export import export_random_init

    out = tmp_path_factory.mktemp("artifacts") / "chair.onnx"
    export_random_init(out, "resunet-small", 0.03, out_channels=16, seed=1)
    return out


@pytest.fixture(scope="session")
def per_category_settings(chair_model, tmp_path_factory) -> Settings:
    """Chairs served by chair_model, tables by the default classical features, and an index of
    PER_CATEGORY_SIZE generated models per category encoded that way."""
    from service.factories import get_extractors

    out = tmp_path_factory.mktemp("per-category-index")
    settings = Settings(
        index_dir=out,
        features={"models": {"chair": chair_model}},
        limits={"min_points": 32, "max_points": 20_000},
    )
    extractors = get_extractors(settings)
    for category, g in (("chair", 2), ("table", 4)):
        extractor = extractors.for_category(category)
        data = build_generated(category, PER_CATEGORY_SIZE, extractor, g, seed=0, progress=False)
        write_category(out, data)
    return settings


# A throwaway PostgreSQL server for the tests of the catalog in PostgreSQL (index/postgres/):
# Debian's server binaries, a cluster in a temp folder, a free loopback port, trust auth.
PG_BINARIES = "/usr/lib/postgresql/*/bin"


def _pg_bindir() -> Path | None:
    """The newest installed server's bin folder, or None."""
    found = [Path(p) for p in glob.glob(PG_BINARIES) if (Path(p) / "initdb").is_file()]
    return max(found, key=lambda p: int(p.parent.name), default=None)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="session")
def postgres_url() -> Iterator[str]:
    """postgresql://... of an empty database `corsair` on a server started for the test run.

    PostgreSQL refuses to run as root: as root, the server runs as the `postgres` user that
    Debian's package creates, in a folder that user owns. Skips when the binaries are missing,
    except under CI=true, where that fails."""
    bindir = _pg_bindir()
    as_root = os.geteuid() == 0
    missing = None
    if bindir is None:
        missing = f"no PostgreSQL server binaries under {PG_BINARIES} (apt-get install postgresql)"
    elif as_root and (shutil.which("runuser") is None or not _user_exists("postgres")):
        missing = "running as root needs runuser and the postgres user to start PostgreSQL"
    if missing:
        if os.environ.get("CI") == "true":
            pytest.fail(missing)
        pytest.skip(missing)
    assert bindir is not None
    root = Path(tempfile.mkdtemp(prefix="corsair-pg-"))  # not under pytest's root-only folder
    as_server = ["runuser", "-u", "postgres", "--"] if as_root else []
    if as_root:
        shutil.chown(root, "postgres", "postgres")
    data, port = root / "data", _free_port()

    def pg(*args: str) -> None:
        subprocess.run([*as_server, *args], cwd=root, check=True, capture_output=True)

    # fsync off: a cluster that lives for one test run needs no durability, and it is faster.
    options = f"-h 127.0.0.1 -p {port} -c unix_socket_directories='' -c fsync=off"
    try:
        pg(str(bindir / "initdb"), "-D", str(data), "-U", "corsair", "--auth=trust",
           "-E", "UTF8", "--no-sync")  # fmt: skip
        pg(str(bindir / "pg_ctl"), "-D", str(data), "-l", str(root / "log"), "-w", "-t", "60",
           "-o", options, "start")  # fmt: skip
    except subprocess.CalledProcessError as exc:
        log = (root / "log").read_text() if (root / "log").exists() else ""
        shutil.rmtree(root, ignore_errors=True)
        pytest.fail(f"PostgreSQL did not start: {exc.stderr.decode()}{log}")
    server = f"postgresql://corsair@127.0.0.1:{port}"
    try:
        with psycopg.connect(f"{server}/postgres", autocommit=True) as conn:
            conn.execute("CREATE DATABASE corsair")
        yield f"{server}/corsair"
    finally:
        try:
            pg(str(bindir / "pg_ctl"), "-D", str(data), "-m", "immediate", "stop")
        finally:
            shutil.rmtree(root, ignore_errors=True)


@pytest.fixture
def db_url(postgres_url) -> Iterator[str]:
    """postgresql://... of a fresh, empty database on the test run's server, dropped after the
    test."""
    name = f"t_{uuid.uuid4().hex[:12]}"
    with psycopg.connect(postgres_url, autocommit=True) as conn:
        conn.execute(f"CREATE DATABASE {name}")
    yield postgres_url.rsplit("/", 1)[0] + f"/{name}"
    with psycopg.connect(postgres_url, autocommit=True) as conn:
        conn.execute(f"DROP DATABASE {name} WITH (FORCE)")


def _user_exists(name: str) -> bool:
    try:
        pwd.getpwnam(name)
    except KeyError:
        return False
    return True

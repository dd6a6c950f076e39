"""A throwaway PostgreSQL server on a free loopback port, for tests, drills and benchmarks.

    with LocalPostgres.start() as pg:
        url = pg.create_database("bench")   # postgresql://corsair@127.0.0.1:PORT/bench
        pg.stop()                           # the fault drills stop and start it again
        pg.start_again()

Debian's server binaries (`apt-get install postgresql`), a cluster in a temp folder, trust
authentication for the superuser `corsair`, no Unix socket. PostgreSQL refuses to run as root:
as root, the server runs as the `postgres` user that Debian's package creates, in a folder that
user owns.
"""

from __future__ import annotations

import glob
import os
import pwd
import shutil
import socket
import subprocess
import tempfile
from pathlib import Path

PG_BINARIES = "/usr/lib/postgresql/*/bin"


class PostgresMissing(RuntimeError):
    """The binaries, or the user to run them as, are not on this machine."""


def bindir() -> Path | None:
    """The newest installed server's bin folder, or None."""
    found = [Path(p) for p in glob.glob(PG_BINARIES) if (Path(p) / "initdb").is_file()]
    return max(found, key=lambda p: int(p.parent.name), default=None)


def missing() -> str | None:
    """Why a server cannot be started here, or None."""
    if bindir() is None:
        return f"no PostgreSQL server binaries under {PG_BINARIES} (apt-get install postgresql)"
    if os.geteuid() == 0 and (shutil.which("runuser") is None or not _user_exists("postgres")):
        return "running as root needs runuser and the postgres user to start PostgreSQL"
    return None


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class LocalPostgres:
    """One cluster in a temp folder, served on 127.0.0.1:port until close()."""

    def __init__(self, root: Path, port: int, durable: bool):
        self.root, self.port, self.durable = root, port, durable
        self.data = root / "data"
        self.server_url = f"postgresql://corsair@127.0.0.1:{port}"
        self._bin = bindir()
        self._as = ["runuser", "-u", "postgres", "--"] if os.geteuid() == 0 else []

    @classmethod
    def start(cls, durable: bool = False) -> LocalPostgres:
        """initdb and start. durable=False turns fsync off: a cluster that lives for one run
        needs no durability, and it is faster; benchmarks of write cost pass True."""
        why = missing()
        if why:
            raise PostgresMissing(why)
        root = Path(tempfile.mkdtemp(prefix="corsair-pg-"))  # not under a root-only folder
        if os.geteuid() == 0:
            shutil.chown(root, "postgres", "postgres")
        pg = cls(root, free_port(), durable)
        try:
            pg._run("initdb", "-D", str(pg.data), "-U", "corsair", "--auth=trust", "-E", "UTF8",
                    "--no-sync")  # fmt: skip
            pg.start_again()
        except BaseException:
            pg.close()
            raise
        return pg

    def start_again(self) -> None:
        """Start the server (after stop()) on the same port and data; waits until it accepts
        connections."""
        options = f"-h 127.0.0.1 -p {self.port} -c unix_socket_directories=''"
        if not self.durable:
            options += " -c fsync=off"
        self._run("pg_ctl", "-D", str(self.data), "-l", str(self.root / "log"), "-w", "-t",
                  "60", "-o", options, "start")  # fmt: skip

    def stop(self, mode: str = "fast") -> None:
        """pg_ctl stop: "fast" (clients disconnected, a clean shutdown) or "immediate" (as a
        crash: recovery on the next start)."""
        self._run("pg_ctl", "-D", str(self.data), "-m", mode, "-w", "stop")

    def create_database(self, name: str) -> str:
        """CREATE DATABASE name; its URL."""
        import psycopg

        with psycopg.connect(f"{self.server_url}/postgres", autocommit=True) as conn:
            conn.execute(f'CREATE DATABASE "{name}"')
        return f"{self.server_url}/{name}"

    def drop_database(self, name: str) -> None:
        import psycopg

        with psycopg.connect(f"{self.server_url}/postgres", autocommit=True) as conn:
            conn.execute(f'DROP DATABASE IF EXISTS "{name}" WITH (FORCE)')

    def log(self) -> str:
        path = self.root / "log"
        return path.read_text(errors="replace") if path.exists() else ""

    def close(self) -> None:
        try:
            if (self.data / "postmaster.pid").exists():
                self.stop("immediate")
        except RuntimeError:
            pass
        finally:
            shutil.rmtree(self.root, ignore_errors=True)

    def __enter__(self) -> LocalPostgres:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _run(self, tool: str, *args: str) -> None:
        assert self._bin is not None
        try:
            subprocess.run([*self._as, str(self._bin / tool), *args], cwd=self.root,
                           check=True, capture_output=True)  # fmt: skip
        except subprocess.CalledProcessError as exc:
            raise RuntimeError(
                f"{tool} failed: {exc.stderr.decode(errors='replace')}{self.log()}"
            ) from exc


def _user_exists(name: str) -> bool:
    try:
        pwd.getpwnam(name)
    except KeyError:
        return False
    return True

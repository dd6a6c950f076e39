"""A real `corsair serve` subprocess for the benchmark: on a free local port, yielded once GET
/ready answers 200, and always stopped when the block ends."""

import socket
import subprocess
import sys
import tempfile
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

HEALTH_TIMEOUT_S = 120.0


def free_port() -> int:
    """A TCP port on 127.0.0.1 that was free a moment ago."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@contextmanager
def served(index: Path) -> Iterator[str]:
    """Run `corsair serve --index index` on a free local port until the block ends; yields its URL.

    The server is always killed on exit, also when start-up or the benchmark fails.
    """
    with serving(index) as (url, _pid):
        yield url


@contextmanager
def serving(index: Path) -> Iterator[tuple[str, int]]:
    """As served, and yields (URL, the server's process id) once GET /ready answers 200."""
    import httpx

    corsair = Path(sys.executable).parent / "corsair"
    port = free_port()
    cmd = [str(corsair), "serve", "--index", str(index), "--port", str(port)]
    with tempfile.TemporaryFile() as server_log:
        proc = subprocess.Popen(
            [*cmd, "--log-level", "warning"], stdout=server_log, stderr=subprocess.STDOUT
        )
        try:
            url = f"http://127.0.0.1:{port}"
            _wait_healthy(httpx, url, proc, server_log)
            yield url, proc.pid
        finally:
            proc.terminate()
            try:
                proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()


def _wait_healthy(httpx, url: str, proc: subprocess.Popen, server_log) -> None:
    """Poll GET /ready until 200 (the index and the extractors are loaded); raise (with the
    server's output) if it dies or times out."""
    deadline = time.monotonic() + HEALTH_TIMEOUT_S
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            server_log.seek(0)
            output = server_log.read().decode(errors="replace")[-2000:]
            raise RuntimeError(f"corsair serve exited with {proc.returncode}:\n{output}")
        try:
            if httpx.get(f"{url}/ready", timeout=2.0).status_code == 200:
                return
        except httpx.TransportError:
            pass  # not listening yet
        time.sleep(0.25)
    raise TimeoutError(f"corsair serve was not healthy within {HEALTH_TIMEOUT_S:.0f} s")

"""The drills' server: `corsair serve` on a free loopback port with the admission limits stated
(MAX_CONCURRENT, MAX_QUEUED), returned once /ready answers 200 and stopped with the signal a
drill chooses; and the small generated index each drill serves a copy of (build_index)."""

from __future__ import annotations

import os
import re
import signal
import socket
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import httpx

from index import store

CORSAIR = Path(sys.executable).with_name("corsair")  # this venv's
START_TIMEOUT_S = 60.0
# The server's admission limits (the defaults, stated so the drills do not depend on them).
MAX_CONCURRENT, MAX_QUEUED = 2, 4


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@dataclass
class Server:
    proc: subprocess.Popen
    port: int
    log: Path

    @property
    def url(self) -> str:
        return f"http://127.0.0.1:{self.port}"

    def rss_kb(self) -> int:
        """Resident set size of the server process, from /proc (Linux)."""
        status = Path(f"/proc/{self.proc.pid}/status").read_text()
        return int(re.search(r"^VmRSS:\s+(\d+) kB", status, flags=re.M).group(1))

    def log_text(self) -> str:
        return self.log.read_text(errors="replace")

    def tail(self, lines: int = 40) -> str:
        return "\n".join(self.log_text().splitlines()[-lines:])

    def stop(self, sig: int = signal.SIGTERM, timeout_s: float = 30.0) -> int:
        """Send `sig` (if still running) and wait; SIGKILL after timeout_s. The return code."""
        if self.proc.poll() is None:
            self.proc.send_signal(sig)
            try:
                self.proc.wait(timeout_s)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        return self.proc.returncode


def start_server(index_dir: Path, log: Path, **settings) -> Server:
    """`corsair serve` on a free loopback port; settings as CORSAIR_* variables, nested keys
    with "__" (limits__max_queued=4). Returns once /ready answers 200."""
    env = {k: v for k, v in os.environ.items() if not k.startswith("CORSAIR_")}
    env |= {"CORSAIR_RELOAD_INTERVAL_S": "0", "CORSAIR_LIMITS__MAX_CONCURRENT": str(MAX_CONCURRENT),
            "CORSAIR_LIMITS__MAX_QUEUED": str(MAX_QUEUED)}  # fmt: skip
    env["CORSAIR_FEATURES__MODELS"] = "{}"  # build_index's classical features for every category
    env |= {f"CORSAIR_{key.upper()}": str(value) for key, value in settings.items()}
    port = free_port()
    argv = [str(CORSAIR), "serve", "--index", str(index_dir), "--host", "127.0.0.1"]
    with open(log, "ab") as out:
        proc = subprocess.Popen(
            [*argv, "--port", str(port)], env=env, stdout=out, stderr=subprocess.STDOUT
        )
    server = Server(proc, port, log)
    deadline = time.monotonic() + START_TIMEOUT_S
    while True:
        if proc.poll() is not None:
            raise RuntimeError(f"corsair serve exited with {proc.returncode}\n{server.tail()}")
        try:
            if httpx.get(server.url + "/ready", timeout=2).status_code == 200:
                return server
        except httpx.TransportError:
            pass
        if time.monotonic() > deadline:
            server.stop(signal.SIGKILL)
            raise RuntimeError(f"corsair serve not ready in {START_TIMEOUT_S} s\n{server.tail()}")
        time.sleep(0.05)


def build_index(out: Path, per_category: int = 8) -> Path:
    """The tests' small index (conftest.small_index): generated chairs and tables."""
    from model.demo import build_generated
    from service.features.classical import ClassicalExtractor

    extractor = ClassicalExtractor()
    for category, g in (("chair", 2), ("table", 4)):
        data = build_generated(category, per_category, extractor, g, seed=0, progress=False)
        store.write_category(out, data)
    return out

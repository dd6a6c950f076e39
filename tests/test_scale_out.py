"""The scale-out topology of docker/README.md, for real on loopback: two replicas started with the
image's entry command, sharing one index folder, behind Debian's nginx running docker/nginx.conf
(only the addresses and temp paths rewritten). Requests spread over both; a replica killed with
SIGKILL mid-run loses no request that the client retried; a write through one replica is served
by the other after its reload."""

import os
import re
import shutil
import signal
import socket
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path

import httpx
import numpy as np
import pytest

from model.shapes import generate
from tests.test_docker import DOCKER, ENTRY_COMMAND, image_env

NGINX = shutil.which("nginx") or next(
    (p for p in ("/usr/sbin/nginx",) if os.access(p, os.X_OK)), None
)
pytestmark = [
    pytest.mark.slow,
    # Under CI=true a missing nginx fails the tests instead (.ci/run installs it).
    pytest.mark.skipif(
        NGINX is None and os.environ.get("CI") != "true",
        reason="nginx is not installed (apt-get install nginx; .ci/run does)",
    ),
]
RELOAD_INTERVAL_S = 0.5
START_TIMEOUT_S = 120.0  # a replica on an empty numba cache compiles every kernel first
# The client's retry policy, as an SDK's: connection errors and 502/503/504, with backoff.
RETRY_STATUSES = {502, 503, 504}
ATTEMPTS = 6
BACKOFF_S = 0.1
TEMP_PATHS = ("client_body", "proxy", "fastcgi", "uwsgi", "scgi")  # nginx's, moved into tmp


@dataclass
class Process:
    name: str
    proc: subprocess.Popen
    port: int
    log: Path

    @property
    def url(self) -> str:
        return f"http://127.0.0.1:{self.port}"

    @property
    def address(self) -> str:
        return f"127.0.0.1:{self.port}"

    def tail(self, lines: int = 30) -> str:
        text = self.log.read_text(errors="replace").splitlines()[-lines:]
        return f"--- {self.name} log ---\n" + "\n".join(text)


@dataclass
class Topology:
    a: Process
    b: Process
    lb: Process

    def logs(self) -> str:
        return "\n".join(p.tail() for p in (self.a, self.b, self.lb))


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def loopback(command: tuple[str, ...], port: int) -> list[str]:
    """The entry command with the container's address replaced by a loopback one."""
    argv = list(command)
    argv[argv.index("--host") + 1] = "127.0.0.1"
    argv[argv.index("--port") + 1] = str(port)
    argv[0] = str(Path(sys.executable).with_name(argv[0]))  # this venv's `corsair`
    return argv


def start_replica(name: str, index_dir: Path, tmp: Path) -> Process:
    port = free_port()
    env = {**os.environ, **image_env(), "CORSAIR_INDEX_DIR": str(index_dir)}
    env["CORSAIR_RELOAD_INTERVAL_S"] = str(RELOAD_INTERVAL_S)
    log = tmp / f"{name}.log"
    with open(log, "w") as out:
        proc = subprocess.Popen(loopback(ENTRY_COMMAND, port), env=env, stdout=out, stderr=out)
    return Process(name, proc, port, log)


def nginx_config(upstreams: list[Process], port: int, tmp: Path) -> str:
    """docker/nginx.conf with loopback addresses for the replicas and nginx, temp files in tmp."""
    text = (DOCKER / "nginx.conf").read_text()
    line = re.search(r"^( *)server replica:8000 (.*);$", text, flags=re.M)
    indent, params = line.group(1), [p for p in line.group(2).split() if p != "resolve"]
    servers = "".join(f"{indent}server {u.address} {' '.join(params)};\n" for u in upstreams)
    text = _once(text, line.group(0) + "\n", servers)  # an IP address needs no `resolve`
    text = _once(text, "listen 80;", f"listen 127.0.0.1:{port};")
    temp = "".join(f"    {kind}_temp_path {tmp}/{kind};\n" for kind in TEMP_PATHS)
    return _once(text, "http {\n", "http {\n" + temp)


def _once(text: str, old: str, new: str) -> str:
    assert text.count(old) == 1, f"docker/nginx.conf no longer has one {old!r}"
    return text.replace(old, new)


def start_nginx(upstreams: list[Process], tmp: Path) -> Process:
    port, conf, log = free_port(), tmp / "nginx.conf", tmp / "nginx.log"
    conf.write_text(nginx_config(upstreams, port, tmp))
    # As root, nginx's workers would switch to `nobody`, who cannot write tmp's temp folders.
    main = f"daemon off; pid {tmp}/nginx.pid;" + (" user root;" if os.geteuid() == 0 else "")
    argv = [NGINX, "-p", str(tmp), "-c", str(conf), "-e", str(tmp / "error.log"), "-g", main]
    with open(log, "w") as out:
        proc = subprocess.Popen(argv, stdout=out, stderr=out)
    return Process("nginx", proc, port, log)


def wait_ready(process: Process, topology_logs) -> None:
    deadline = time.monotonic() + START_TIMEOUT_S
    while True:
        assert process.proc.poll() is None, f"{process.name} exited\n{topology_logs()}"
        try:
            if httpx.get(process.url + "/ready", timeout=2).status_code == 200:
                return
        except httpx.TransportError:
            pass
        assert time.monotonic() < deadline, f"{process.name} not ready\n{topology_logs()}"
        time.sleep(0.1)


def stop(process: Process) -> None:
    if process.proc.poll() is None:
        process.proc.terminate()
        try:
            process.proc.wait(10)
        except subprocess.TimeoutExpired:
            process.proc.kill()
            process.proc.wait()


@pytest.fixture
def topology(small_index, tmp_path):
    index_dir = shutil.copytree(small_index, tmp_path / "index")  # the shared volume
    a, b = (start_replica(n, index_dir, tmp_path) for n in ("replica-a", "replica-b"))
    lb = start_nginx([a, b], tmp_path)
    top = Topology(a, b, lb)
    try:
        for p in (a, b, lb):
            wait_ready(p, top.logs)
        yield top
    finally:
        for p in (lb, a, b):
            stop(p)


def with_retries(client: httpx.Client, method: str, url: str, **kwargs):
    """(response, attempts): the request retried on connection errors and 502/503/504."""
    for attempt in range(1, ATTEMPTS + 1):
        try:
            r = client.request(method, url, **kwargs)
            if r.status_code not in RETRY_STATUSES:
                return r, attempt
        except httpx.TransportError:
            pass
        time.sleep(min(BACKOFF_S * 2 ** (attempt - 1), 1.0))
    raise AssertionError(f"{method} {url}: no answer after {ATTEMPTS} attempts")


def upstreams(r: httpx.Response) -> list[str]:
    """The replicas nginx tried for this answer, in order (the last one answered)."""
    return [u.strip() for u in r.headers["X-Upstream"].split(",")]


def served(replica: Process, route: str) -> int:
    """Requests to `route` that `replica` answered 200, from its own /metrics."""
    text = httpx.get(replica.url + "/metrics", timeout=5).text
    pattern = rf'corsair_http_requests_total\{{[^}}]*route="{re.escape(route)}"[^}}]*status="200"'
    return sum(int(float(m)) for m in re.findall(pattern + r"[^}]*\} (\S+)", text))


CHAIR = generate("chair", 3).sample(2000, seed=1).tolist()
RETRIEVE = {"category": "chair", "points": CHAIR, "k": 3}
REGISTER = {"category": "chair", "points": CHAIR, "top_k": 1, "seed": 0}


def test_requests_spread_over_both_replicas(topology):
    with httpx.Client(base_url=topology.lb.url, timeout=30) as client:
        answers = [client.post("/retrieve", json=RETRIEVE) for _ in range(12)]
    assert all(r.status_code == 200 for r in answers), answers[0].text
    # Both replicas answered, the same: they serve one index.
    by = [upstreams(r)[-1] for r in answers]
    assert set(by) == {topology.a.address, topology.b.address}, by
    assert all(r.json()["results"] == answers[0].json()["results"] for r in answers)
    # Each replica's own request count agrees with what nginx reports.
    for replica in (topology.a, topology.b):
        assert served(replica, "/retrieve") == by.count(replica.address)


def test_a_write_through_one_replica_is_served_by_the_other(topology):
    new = generate("chair", 20).sample(4000, seed=0).tolist()
    body = {"cad_id": "added-chair", "category": "chair", "points": new}
    r = httpx.post(topology.a.url + "/models", json=body, timeout=30)
    assert r.status_code == 201, r.text
    written, url = time.monotonic(), topology.b.url + "/models/added-chair?category=chair"
    while httpx.get(url, timeout=5).status_code != 200:
        assert time.monotonic() - written < RELOAD_INTERVAL_S + 5, "replica B did not reload"
        time.sleep(0.05)
    # B retrieves it (its FAISS index was reloaded, not only the listing), and so does the LB.
    query = {"category": "chair", "points": generate("chair", 20).sample(2000, seed=5).tolist()}
    for base in (topology.b.url, topology.lb.url, topology.lb.url):
        r = httpx.post(base + "/retrieve", json={**query, "k": 1}, timeout=30)
        assert r.json()["results"][0]["cad_id"] == "added-chair", r.text


def test_a_killed_replica_loses_no_retried_request(topology):
    n, killed_after = 24, 6
    with httpx.Client(base_url=topology.lb.url, timeout=30) as client:
        reference = client.post("/register", json=REGISTER)
        assert reference.status_code == 200, reference.text
        with ThreadPoolExecutor(3) as pool:
            futures = [
                pool.submit(with_retries, client, "POST", "/register", json=REGISTER)
                for _ in range(n)
            ]
            while sum(f.done() for f in futures) < killed_after:
                time.sleep(0.01)
            os.kill(topology.a.proc.pid, signal.SIGKILL)
            results = [f.result() for f in futures]
        assert topology.a.proc.wait(5) == -signal.SIGKILL
        # Every request got its answer, the same as before the kill (a seeded /register).
        for r, _ in results:
            assert r.status_code == 200, r.text
            assert r.json()["cad_id"] == reference.json()["cad_id"]
            assert np.allclose(r.json()["R"], reference.json()["R"], atol=1e-6)
        # The failover was exercised: nginx moved a request on, or the client retried one.
        moved = [r for r, attempts in results if len(upstreams(r)) > 1 or attempts > 1]
        assert moved, f"no request met the killed replica\n{topology.logs()}"
        # The survivor keeps serving, alone.
        after = [client.post("/retrieve", json=RETRIEVE) for _ in range(6)]
    assert all(r.status_code == 200 and upstreams(r)[-1] == topology.b.address for r in after)


def test_the_viewer_is_served_through_the_load_balancer(topology):
    from service.api.routes.viewer import STATIC_DIR

    if not (STATIC_DIR / "index.html").is_file() and os.environ.get("CI") != "true":
        pytest.skip("the viewer is not built (make viewer)")
    with httpx.Client(base_url=topology.lb.url, timeout=30) as client:
        first = client.get("/", follow_redirects=False)
        assert first.status_code == 307 and first.headers["location"] == "/viewer/"
        page = client.get("/viewer/")
        assert page.status_code == 200 and "text/html" in page.headers["content-type"]
        assert "connect-src 'self'" in page.headers["content-security-policy"]
        assert client.get("/viewer/app.js").status_code == 200

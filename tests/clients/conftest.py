"""A real corsair server on a free loopback port, and the sync and async clients behind one face,
so every SDK test body runs against both."""

import asyncio
import inspect
import shutil
import socket
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass

import pytest
import uvicorn

from corsair_client import AsyncCorsairClient, CorsairClient
from service.api.main import create_app
from service.settings import Settings


@dataclass(frozen=True)
class Server:
    url: str
    api_key: str = "sdk-test-key"  # needed by writes
    max_points: int = 20_000


class Synced:
    """An AsyncCorsairClient whose coroutine methods run to completion on one private loop
    (one loop for all calls: the httpx.AsyncClient's connections belong to it)."""

    def __init__(self, client: AsyncCorsairClient, loop: asyncio.AbstractEventLoop) -> None:
        self._client, self._loop = client, loop

    def __getattr__(self, name):
        attr = getattr(self._client, name)
        if not inspect.iscoroutinefunction(attr):
            return attr
        return lambda *args, **kwargs: self._loop.run_until_complete(attr(*args, **kwargs))

    def close(self) -> None:
        self._loop.run_until_complete(self._client.aclose())
        self._loop.close()


@contextmanager
def serving(settings: Settings) -> Iterator[str]:
    """create_app(settings) under uvicorn in a thread on a free loopback port: its URL."""
    app = create_app(settings)
    sock = socket.socket()
    sock.bind(("127.0.0.1", 0))
    server = uvicorn.Server(uvicorn.Config(app, log_level="warning", access_log=False))
    thread = threading.Thread(target=server.run, kwargs={"sockets": [sock]}, daemon=True)
    thread.start()
    deadline = time.monotonic() + 30
    while not server.started:
        if time.monotonic() > deadline or not thread.is_alive():
            raise RuntimeError("the test server did not start")
        time.sleep(0.02)
    try:
        yield f"http://127.0.0.1:{sock.getsockname()[1]}"
    finally:
        server.should_exit = True
        thread.join(10)


@pytest.fixture(scope="session")
def server(small_index, tmp_path_factory) -> Iterator[Server]:
    """A uvicorn server in a thread, on a private copy of the small index (the tests write)."""
    index = shutil.copytree(small_index, tmp_path_factory.mktemp("sdk") / "index")
    limits = {"min_points": 32, "max_points": Server.max_points}
    with serving(Settings(index_dir=index, limits=limits, api_key=Server.api_key)) as url:
        yield Server(url)


def make_client(kind: str, **kwargs):
    """A CorsairClient, or an AsyncCorsairClient wrapped in Synced."""
    if kind == "sync":
        return CorsairClient(**kwargs)
    return Synced(AsyncCorsairClient(**kwargs), asyncio.new_event_loop())


@pytest.fixture(params=["sync", "async"])
def kind(request) -> str:
    return request.param


@pytest.fixture
def connect(kind):
    """connect(**client kwargs) -> a client of this test's kind, closed after the test."""
    made = []

    def _connect(**kwargs):
        made.append(make_client(kind, **kwargs))
        return made[-1]

    yield _connect
    for client in made:
        client.close()

"""The real server the load and fleet drills run against."""

import shutil

import pytest

from bench.drill.server import start_server


@pytest.fixture(scope="module")
def server(small_index, tmp_path_factory, request):
    """A `corsair serve` on loopback, on a private copy of the small index: one per module."""
    tmp = tmp_path_factory.mktemp(request.module.__name__.rsplit(".", 1)[-1])
    index_dir = shutil.copytree(small_index, tmp / "index")
    server = start_server(index_dir, tmp / "serve.log")
    yield server
    server.stop()

"""Faults on a real `corsair serve`: the index reloaded under load, SIGKILL during uploads,
SIGTERM with requests in flight. `corsair drill` (bench/drill/) runs the same drills longer."""

import shutil

import pytest

from bench.drill.faults import kill_drill, reload_drill, term_drill
from bench.drill.server import start_server
from index.store import MANIFEST, CadIndex

pytestmark = pytest.mark.slow


@pytest.fixture
def index_dir(small_index, tmp_path):
    return shutil.copytree(small_index, tmp_path / "index")


def test_a_reload_under_load_drops_no_request(index_dir, tmp_path):
    server = start_server(index_dir, tmp_path / "serve.log", reload_interval_s=0.2)
    try:
        r = reload_drill(server, index_dir, seconds=2.5, threads=3)
    finally:
        server.stop()
    assert r["reloads"] >= 2, (r, server.tail())  # the watcher did swap under the requests
    assert r["accepted"] == r["tried"] > 0, (r, server.tail())
    assert r["unknown_cad_ids"] == [], r


def test_sigkill_during_uploads_keeps_every_acknowledged_model(index_dir, tmp_path):
    r = kill_drill(index_dir, tmp_path / "serve.log", rounds=2, seed=0, kill_after_s=(0.4, 1.2))
    assert r["broken_restarts"] == 0, r  # each restart loaded the old or the new index
    assert r["lost_models"] == 0, r
    assert r["acknowledged"] > 0 and r["unanswered"] > 0, r  # the kills cut uploads off
    assert r["server_errors"] == 0 and r["failed"] == 0, r
    # The folder is a whole index: the manifest names only folders that are there.
    index = CadIndex.load(index_dir)
    assert len(index.categories["chair"]) == 8 + r["acknowledged"] + r["committed_anyway"]
    assert (index_dir / MANIFEST).is_file()


def test_sigterm_lets_requests_in_flight_finish(index_dir, tmp_path):
    server = start_server(index_dir, tmp_path / "serve.log")
    try:
        r = term_drill(server, slow=3)
    finally:
        server.stop()
    assert r["accepted"] == r["tried"] == 3, (r, server.tail())  # running and queued ones
    assert r["graceful_shutdown_logged"], server.tail()
    # uvicorn re-raises the SIGTERM it handled once it has shut down: -15, or 0.
    assert r["exit_code"] in (0, -15), r

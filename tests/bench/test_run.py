"""bench/run.py: the pure summaries, the bounded-load runner against real servers, the
encoder timing through the pipeline, and the synthetic indexes of the memory measurement.

No timing is asserted: only counts, keys and sizes."""

import json
import socket
import threading
import time
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer

import httpx
import numpy as np
import pytest
import uvicorn

from bench import run as bench
from index.store import CadIndex, read_category
from service.api.main import create_app
from service.pipeline import Pipeline
from service.settings import Settings

# -- pure functions ------------------------------------------------------------------------------


def test_latency_summary_gives_the_percentiles_of_the_values():
    values = [float(v) for v in range(1, 101)]  # 1..100 ms
    s = bench.latency_summary(values)
    assert s == {"n": 100, "median_ms": 50.5, "p90_ms": 90.1, "p99_ms": 99.0}


def test_latency_summary_of_nothing_is_nan():
    s = bench.latency_summary([])
    assert s["n"] == 0 and np.isnan(s["median_ms"]) and np.isnan(s["p99_ms"])


def test_summarise_load_counts_503s_apart_and_times_only_answered_requests():
    outcomes = [
        bench.Outcome(200, 10.0),
        bench.Outcome(200, 30.0),
        bench.Outcome(503, 1.0, retry_after=True),
        bench.Outcome(503, 1.0, retry_after=False),
        bench.Outcome(500, 5.0),
        bench.Outcome(None, 2.0),
    ]
    r = bench.summarise_load(3, outcomes, wall_s=0.5)
    assert r["clients"] == 3 and r["requests"] == 6
    assert (r["ok"], r["status_503"], r["status_503_retry_after"], r["errors"]) == (2, 2, 1, 2)
    assert r["p50_ms"] == 20.0 and r["p99_ms"] == pytest.approx(29.8)
    assert r["throughput_rps"] == 4.0  # 2 answered in 0.5 s


def test_slope_per_1k_models():
    assert bench.slope_per_1k([0, 1000], [100.0, 250.0]) == pytest.approx(150.0)
    # least squares over three sizes: 100 + 0.14 MiB a model, with noise that cancels out
    assert bench.slope_per_1k([0, 1000, 2000], [101.0, 238.0, 381.0]) == pytest.approx(140.0)
    assert bench.slope_per_1k([0, 200], [50.0, 50.0]) == pytest.approx(0.0, abs=1e-9)


@pytest.mark.parametrize("models, values", [([1000], [1.0]), ([5, 5], [1.0, 2.0]), ([0, 1], [1])])
def test_slope_per_1k_needs_two_distinct_sizes(models, values):
    with pytest.raises(ValueError):
        bench.slope_per_1k(models, values)


def test_process_memory_of_this_process():
    import os

    mem = bench.process_memory_kib(os.getpid())
    assert 0 < mem["rss_kib"] <= mem["hwm_kib"]


@pytest.mark.parametrize(
    "argv",
    [
        ["--load-requests", "0"],
        ["--encode-repeats", "0"],
        ["--load-clients", "0", "2"],
        ["--memory-models", "1000"],
        ["--memory-models", "200", "200"],
        ["--memory-models", "-1", "200"],
    ],
)
def test_main_refuses_options_out_of_range(argv, small_index):
    with pytest.raises(SystemExit) as exc:
        bench.main(["--index", str(small_index), *argv])
    assert exc.value.code == 2


# -- the bounded load ----------------------------------------------------------------------------


class _EveryOtherRefused(BaseHTTPRequestHandler):
    """GET: 200; POST: 200 and 503 (with Retry-After) in turn, across all connections."""

    protocol_version = "HTTP/1.1"
    lock = threading.Lock()
    posts = 0

    def _answer(self, status: int, headers: dict[str, str]) -> None:
        body = b"{}"
        self.send_response(status)
        for key, value in {"content-length": str(len(body)), **headers}.items():
            self.send_header(key, value)
        self.end_headers()
        self.wfile.write(body)

    def do_GET(self):  # noqa: N802 (http.server's name)
        self._answer(200, {})

    def do_POST(self):  # noqa: N802
        self.rfile.read(int(self.headers["content-length"]))
        with self.lock:
            type(self).posts += 1
            refuse = self.posts % 2 == 0
        if refuse:
            self._answer(503, {"Retry-After": "1"})
        else:
            self._answer(200, {})

    def log_message(self, *args):
        pass


@pytest.fixture
def fake_server():
    httpd = ThreadingHTTPServer(("127.0.0.1", 0), _EveryOtherRefused)
    _EveryOtherRefused.posts = 0
    thread = threading.Thread(target=httpd.serve_forever, daemon=True)
    thread.start()
    yield f"http://127.0.0.1:{httpd.server_address[1]}"
    httpd.shutdown()
    httpd.server_close()


def test_run_clients_sends_clients_x_requests_and_never_retries_a_503(fake_server):
    requests = [("/register", b'{"a": 1}'), ("/register", b'{"a": 2}')]
    outcomes, wall_s = bench.run_clients(fake_server, requests, clients=3, per_client=4)
    assert len(outcomes) == 12 == _EveryOtherRefused.posts  # no retries: one POST each
    assert sum(o.status == 503 for o in outcomes) == 6
    assert all(o.retry_after for o in outcomes if o.status == 503)
    assert all(o.status in (200, 503) and o.ms >= 0 for o in outcomes) and wall_s > 0
    r = bench.summarise_load(3, outcomes, wall_s)
    assert (r["ok"], r["status_503"], r["errors"]) == (6, 6, 0)


def test_run_clients_fails_loudly_when_nothing_listens():
    with socket.socket() as s:  # a port nobody listens on, once closed
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    with pytest.raises(httpx.ConnectError):  # the untimed connect before the start
        bench.run_clients(f"http://127.0.0.1:{port}", [("/x", b"{}")], 1, 1)
    with pytest.raises((httpx.ConnectError, threading.BrokenBarrierError)):  # and none hangs
        bench.run_clients(f"http://127.0.0.1:{port}", [("/x", b"{}")], 3, 1)


@pytest.fixture(scope="module")
def app_url(settings):
    """The real app on uvicorn in a thread, on the small index."""
    sock = socket.socket()
    sock.bind(("127.0.0.1", 0))
    server = uvicorn.Server(
        uvicorn.Config(create_app(settings), log_level="warning", access_log=False)
    )
    thread = threading.Thread(target=server.run, kwargs={"sockets": [sock]}, daemon=True)
    thread.start()
    deadline = time.monotonic() + 30
    while not server.started:
        assert time.monotonic() < deadline and thread.is_alive(), "the test server did not start"
        time.sleep(0.02)
    yield f"http://127.0.0.1:{sock.getsockname()[1]}"
    server.should_exit = True
    thread.join(10)


def test_time_load_against_the_app(app_url):
    pairs = bench.make_pairs(2, 600)
    load = bench.time_load(app_url, pairs, clients=[1, 2], per_client=2)
    assert list(load) == list(bench.LOAD_ENDPOINTS)
    for rows in load.values():
        assert [r["clients"] for r in rows] == [1, 2]
        for r in rows:
            assert r["requests"] == 2 * r["clients"]
            assert r["ok"] + r["status_503"] == r["requests"] and r["errors"] == 0
            assert r["ok"] == 0 or r["p50_ms"] > 0


# -- encoder time --------------------------------------------------------------------------------


def test_time_encoder_names_the_extractor_of_each_category(settings):
    pipeline = Pipeline.from_settings(settings)
    out = bench.time_encoder(pipeline, ["chair", "table"], sizes=[300, 900], repeats=2)
    assert list(out) == ["chair", "table"]
    for entry in out.values():
        assert entry["extractor"]["name"] == "classical-fpfh"
        assert [r["points"] for r in entry["sizes"]] == [300, 900]
        for r in entry["sizes"]:
            assert r["n"] == 2 and r["median_ms"] > 0 and 0 < r["median_voxels"] <= r["points"]


def test_time_encoder_uses_the_category_s_own_learned_model(per_category_settings):
    pipeline = Pipeline.from_settings(per_category_settings)
    out = bench.time_encoder(pipeline, ["chair", "table"], sizes=[400], repeats=1)
    assert out["chair"]["extractor"]["name"] == pipeline.extractor_for("chair").name
    assert out["chair"]["extractor"]["name"] != "classical-fpfh"
    assert out["table"]["extractor"]["name"] == "classical-fpfh"


# -- memory --------------------------------------------------------------------------------------


def test_synthetic_index_copies_the_template_s_sizes_and_features(small_index, tmp_path):
    nbytes = bench.synthetic_index(small_index, tmp_path / "n11", 11)
    index = CadIndex.load(tmp_path / "n11")
    assert {k: len(v) for k, v in index.categories.items()} == {"chair": 6, "table": 5}
    total = 0
    for name, cat in index.categories.items():
        template = read_category(small_index, name)
        assert cat.extractor == template.extractor and cat.scale == template.scale
        assert cat.symmetry_classes == template.symmetry_classes
        for j, cad_id in enumerate(cat.cad_ids):
            m, src = cat.get(cad_id), template.models[j % len(template.models)]
            assert m.xyz.shape == src.xyz.shape and m.local.shape == src.local.shape
            assert m.xyz.dtype == m.local.dtype == np.float32
            assert np.allclose(m.xyz, src.xyz, atol=1e-3) and not np.array_equal(m.xyz, src.xyz)
            total += m.xyz.nbytes + m.local.nbytes + m.global_.nbytes
    assert nbytes == total
    # and the service with the template's settings serves it
    Pipeline.from_settings(Settings(index_dir=tmp_path / "n11"))


def test_synthetic_index_of_no_models_has_no_categories(small_index, tmp_path):
    assert bench.synthetic_index(small_index, tmp_path / "n0", 0) == 0
    assert json.loads((tmp_path / "n0" / "manifest.json").read_text())["categories"] == {}
    assert CadIndex.load(tmp_path / "n0").categories == {}


@pytest.mark.slow
def test_measure_memory_serves_each_size_and_reports_the_slope(small_index):
    m = bench.measure_memory(small_index, [0, 40])
    assert [r["models"] for r in m["rows"]] == [0, 40]
    assert all(0 < r["rss_mib"] <= r["hwm_mib"] for r in m["rows"])
    assert m["rows"][0]["arrays_mib"] == 0 < m["rows"][1]["arrays_mib"]
    assert m["arrays_mib_per_1k_models"] == pytest.approx(
        1000 / 40 * m["rows"][1]["arrays_mib"], rel=0.01
    )
    assert "RSS" in m["method"] and np.isfinite(m["rss_mib_per_1k_models"])


# -- the report ----------------------------------------------------------------------------------


def test_markdown_has_a_table_for_every_measurement():
    http_row = {"median_ms": 1.0, "p90_ms": 2.0, "server_median_ms": {"encode": 0.5}}
    load_row = {"clients": 2, "requests": 4, "ok": 3, "status_503": 1,
                "status_503_retry_after": 1, "errors": 0, "p50_ms": 5.0, "p99_ms": 9.0,
                "throughput_rps": 2.5, "wall_s": 1.2}  # fmt: skip
    report = {
        "machine": {"cpu_count": 2, "processor": "x86_64", "python": "3.11", "load_average_1m": 1},
        "config": {
            "pairs": 2,
            "repeats": 1,
            "points": 500,
            "encode_repeats": 3,
            "load_requests_per_client": 2,
            "limits": {"max_concurrent": 2, "max_queued": 4},
        },
        "http": {"POST /retrieve (k=5)": http_row},
        "retrieval": {"top1": 1, "top5": 2},
        "in_process": {
            k: {"median_ms": 1.0, "success_rate": 1.0, "median_rre_deg": 0.1}
            for k in ("corsair", "open3d")
        },
        "ratio_ours_over_open3d": 1.0,
        "load": {"POST /register (default top_k=3)": [load_row]},
        "encoder": {
            "chair": {
                "extractor": {"name": "classical-fpfh", "version": "1"},
                "sizes": [
                    {"points": 2000, "n": 3, "median_ms": 4.0, "p90_ms": 5.0, "median_voxels": 700}
                ],
            }
        },
        "memory": {
            "method": bench.MEMORY_METHOD,
            "rows": [
                {"models": 0, "rss_mib": 120.0, "hwm_mib": 121.0, "arrays_mib": 0.0},
                {"models": 1000, "rss_mib": 270.0, "hwm_mib": 280.0, "arrays_mib": 142.0},
            ],
            "rss_mib_per_1k_models": 150.0,
            "hwm_mib_per_1k_models": 159.0,
            "arrays_mib_per_1k_models": 142.0,
        },
    }
    text = bench.markdown(report)
    assert "| POST /retrieve (k=5) | 1.0 | - | 2.0 | 0.5 |" in text  # a report without categories
    http_row["median_ms_by_category"] = {"table": 3.0, "chair": 1.5}
    report["in_process"]["corsair"]["median_ms_by_category"] = {"chair": 0.5, "table": 2.0}
    text = bench.markdown(report)
    assert "| POST /retrieve (k=5) | 1.0 | 1.5 / 3.0 | 2.0 | 0.5 |" in text
    assert "| corsair (symmetry-aided) | 1.0 | 0.5 / 2.0 | 100% | 0.1 |" in text
    assert "| POST /register (default top_k=3) | 2 | 5.0 | 9.0 | 2.5 | 1/4 | 0 |" in text
    assert "| chair | classical-fpfh 1 | 2,000 | 4.0 | 5.0 | 700 |" in text
    assert "| 1,000 | 270.0 | 280.0 | 142.0 |" in text
    assert "150.0 MiB resident" in text


def test_measure_prepared_counts_every_model_and_fills_the_engine_caches(settings):
    pipeline = Pipeline.from_settings(settings)
    out = bench.measure_prepared(pipeline)
    assert out["models"] == 16  # 8 chairs + 8 tables of the small index
    assert out["field_kib_median"] > 1 and out["traced_kib_per_model"] > out["field_kib_median"]
    assert len(pipeline.engine._cad_scorers._entries) == 16
    text = "\n".join(bench.markdown_memory({"memory": _MEMORY, "prepared": out}))
    assert f"{out['traced_kib_per_model']} KiB per model traced over the 16 models" in text


_MEMORY = {
    "method": "m", "rows": [], "rss_mib_per_1k_models": 1.0, "hwm_mib_per_1k_models": 1.0,
    "arrays_mib_per_1k_models": 1.0,
}  # fmt: skip


def test_medians_by_category_split_the_groups():
    """Chairs and tables take different times; the median over both sits between them."""
    values, cats = [10.0, 11.0, 12.0, 30.0, 31.0, 32.0], ["chair"] * 3 + ["table"] * 3
    assert bench.by_category(values, cats) == {"chair": 11.0, "table": 31.0}


def test_methods_take_turns_on_each_pair_and_are_summarised_apart():
    # Side by side: each pair is solved by every method before the next pair, the first method
    # alternating, so that a machine whose speed drifts slows them alike.
    pairs = bench.make_pairs(3, 200)  # chair, table, chair
    calls = []

    def solver(name, turn):
        def solve(pair):
            calls.append((name, pair.cad_id))
            return pair.rot @ turn

        return solve

    off = np.diag([1.0, -1.0, -1.0])  # a half turn about x: the up axis upside down
    out = bench.time_methods({"a": solver("a", np.eye(3)), "b": solver("b", off)}, pairs, 2)
    timed = calls[2:]  # after one warm-up call each
    assert len(timed) == 2 * 2 * len(pairs)
    for step in range(0, len(timed), 2):
        assert {timed[step][0], timed[step + 1][0]} == {"a", "b"}  # both on one pair in turn
        assert timed[step][1] == timed[step + 1][1]
    assert [timed[s][0] for s in range(0, len(timed), 2)] == ["a", "b", "a", "b", "a", "b"]
    assert out["a"]["success_rate"] == 1.0 and out["b"]["success_rate"] == 0.0
    assert out["b"]["median_rre_deg"] == pytest.approx(180.0)
    assert set(out["a"]["median_ms_by_category"]) == {"chair", "table"}

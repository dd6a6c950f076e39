"""bench/report.py: the benchmark's Markdown, a table for every measurement."""

from bench.memory import MEMORY_METHOD
from bench.report import markdown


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
            for k in ("corsair", "open3d", "open3d-icp", "fgr-icp")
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
            "method": MEMORY_METHOD,
            "rows": [
                {"models": 0, "rss_mib": 120.0, "hwm_mib": 121.0, "arrays_mib": 0.0},
                {"models": 1000, "rss_mib": 270.0, "hwm_mib": 280.0, "arrays_mib": 142.0},
            ],
            "rss_mib_per_1k_models": 150.0,
            "hwm_mib_per_1k_models": 159.0,
            "arrays_mib_per_1k_models": 142.0,
        },
    }
    text = markdown(report)
    assert "| POST /retrieve (k=5) | 1.0 | - | 2.0 | 0.5 |" in text  # a report without categories
    http_row["median_ms_by_category"] = {"table": 3.0, "chair": 1.5}
    report["in_process"]["corsair"]["median_ms_by_category"] = {"chair": 0.5, "table": 2.0}
    text = markdown(report)
    assert "| POST /retrieve (k=5) | 1.0 | 1.5 / 3.0 | 2.0 | 0.5 |" in text
    assert "| corsair (symmetry-aided + ICP) | 1.0 | 0.5 / 2.0 | 100% | 0.1 |" in text
    assert "| Open3D FPFH + RANSAC 100k + ICP | 1.0 | - | 100% | 0.1 |" in text
    assert "Time ratio corsair / Open3D RANSAC + ICP: 1.00" in text
    assert "| POST /register (default top_k=3) | 2 | 5.0 | 9.0 | 2.5 | 1/4 | 0 |" in text
    assert "| chair | classical-fpfh 1 | 2,000 | 4.0 | 5.0 | 700 |" in text
    assert "| 1,000 | 270.0 | 280.0 | 142.0 |" in text
    assert "150.0 MiB resident" in text

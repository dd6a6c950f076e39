"""Benchmark of the learned feature backend on CPU, for model/README.md (not a test).

    .venv/bin/python -m bench.encoder --repeats 20 [--model model/artifacts/NAME.onnx]

For each input size, a fresh process (so peak memory is per size) serves the model as the
service does (LearnedExtractor, onnxruntime) on generate("chair", i).sample(n), i = 0..repeats-1,
and reports medians of: voxelisation, kernel maps, encoder (session.run) and the whole extract.
Without --model, an untrained default ResUNet is exported first (needs torch): weights do not
change the timings. Target: maps + encoder <= 40 ms for a 5k-point query at voxel 0.03.
"""

from __future__ import annotations

import argparse
import multiprocessing
import os
import platform
import statistics
import tempfile
import time
import tracemalloc
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

SIZES = (2_000, 5_000, 20_000, 100_000)
TARGET_MS = 40.0


def _rss_mib(field: str) -> float:
    """VmRSS (current) or VmHWM (peak since the last reset) of this process, MiB."""
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith(field + ":"):
            return int(line.split()[1]) / 1024
    return float("nan")


def _reset_peak_rss() -> None:
    # Writing 5 to clear_refs resets VmHWM (Linux >= 4.0), so the peak excludes model loading.
    Path("/proc/self/clear_refs").write_text("5")


def _ms(fn, *args):
    start = time.perf_counter()
    out = fn(*args)
    return out, (time.perf_counter() - start) * 1e3


def _bench_size(model: str, n: int, repeats: int, threads: int) -> dict:
    """One size, in its own process: medians over `repeats` chairs."""
    from model.shapes import generate
    from service.features.invariants import input_features
    from service.features.kernel_maps import build_kernel_maps, voxelise
    from service.features.learned import OUTPUT_NAMES, LearnedExtractor

    extractor = LearnedExtractor(model, intra_op_threads=threads)
    session = extractor._session  # the bench times the session alone, too
    clouds = [generate("chair", i).sample(n) for i in range(repeats)]
    extractor.extract(clouds[0])  # warm-up: onnxruntime allocates its arena on the first run
    loaded = _rss_mib("VmRSS")
    _reset_peak_rss()
    rows = []
    for xyz in clouds:
        voxels, t_vox = _ms(voxelise, xyz, extractor.voxel_size)
        maps, t_maps = _ms(build_kernel_maps, voxels.coords)
        feats, t_in = _ms(
            input_features, extractor.input_features, voxels.means, extractor.voxel_size
        )
        feeds = {"feats": feats, **maps.maps}
        _, t_enc = _ms(session.run, OUTPUT_NAMES, feeds)
        _, t_all = _ms(extractor.extract, xyz)
        rows.append((t_vox, t_maps, t_in, t_enc, t_all, *maps.sizes))
    peak = _rss_mib("VmHWM")
    tracemalloc.start()
    build_kernel_maps(voxelise(clouds[0], extractor.voxel_size).coords)
    maps_peak = tracemalloc.get_traced_memory()[1] / 2**20
    tracemalloc.stop()
    medians = [statistics.median(col) for col in zip(*rows, strict=True)]
    keys = ("voxelise_ms", "maps_ms", "inputs_ms", "encoder_ms", "extract_ms")
    keys += ("n_s1", "n_s2", "n_s4", "n_s8")
    result = {"points": n, **dict(zip(keys, medians, strict=True))}
    return result | {"rss_loaded_mib": loaded, "rss_peak_mib": peak, "maps_peak_mib": maps_peak}


def markdown(results: list[dict], model: str, threads: int, repeats: int) -> str:
    lines = [
        f"model {Path(model).name}, onnxruntime intra-op threads {threads}, {os.cpu_count()} CPUs "
        f"({platform.processor() or platform.machine()}), medians of {repeats} chairs",
        "",
        "| points | voxels s1/s2/s4/s8 | voxelise ms | maps ms | inputs ms | encoder ms | sum ms"
        " | extract ms | peak RSS MiB (after load) | maps peak MiB |",
        "| ---: | --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: |",
    ]
    for r in results:
        voxels = "/".join(f"{r[k]:.0f}" for k in ("n_s1", "n_s2", "n_s4", "n_s8"))
        total = r["voxelise_ms"] + r["maps_ms"] + r["inputs_ms"] + r["encoder_ms"]
        lines.append(
            f"| {r['points']:,} | {voxels} | {r['voxelise_ms']:.1f} | {r['maps_ms']:.1f} | "
            f"{r['inputs_ms']:.1f} | {r['encoder_ms']:.1f} | {total:.1f} | {r['extract_ms']:.1f} | "
            f"{r['rss_peak_mib']:.0f} ({r['rss_loaded_mib']:.0f}) | {r['maps_peak_mib']:.1f} |"
        )
    five = next((r for r in results if r["points"] == 5_000), None)
    if five is not None:
        verdict = "meets" if five["extract_ms"] <= TARGET_MS else "misses"
        ms = five["extract_ms"]
        lines += ["", f"5k points: extract {ms:.1f} ms, {verdict} the {TARGET_MS:.0f} ms target"]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--model", help=".onnx to serve (default: export an untrained ResUNet)")
    parser.add_argument("--repeats", type=int, default=20)
    parser.add_argument("--threads", type=int, default=2, help="onnxruntime intra-op threads")
    parser.add_argument("--sizes", type=int, nargs="+", default=list(SIZES))
    args = parser.parse_args(argv)
    with tempfile.TemporaryDirectory() as tmp:
        model = args.model
        if model is None:
            from model.encoder.export import export_random_init

            model = str(Path(tmp) / "resunet-untrained.onnx")
            export_random_init(model)
        results = []
        for n in args.sizes:
            # A fresh process per size: its peak memory is that size's alone, and no torch.
            spawn = multiprocessing.get_context("spawn")
            with ProcessPoolExecutor(1, mp_context=spawn) as pool:
                results.append(
                    pool.submit(_bench_size, model, n, args.repeats, args.threads).result()
                )
        print(markdown(results, model, args.threads, args.repeats))


if __name__ == "__main__":
    main()

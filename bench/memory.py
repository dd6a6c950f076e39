"""The service's resident memory per 1,000 CAD models: a fresh `corsair serve` per catalog size,
on an index of synthetic copies of the catalog's own models (the same array sizes), its RSS read
once /ready answers, reported as the slope; and what registering against a model keeps on top
of that (engine.prepare), traced in process."""

import json
import re
import shutil
import tempfile
import tracemalloc
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from bench.server import serving
from index import store
from service.pipeline import Pipeline

MEMORY_MODELS = (0, 1_000, 2_000)  # catalog sizes of the memory measurement
MEMORY_METHOD = (
    "RSS of a fresh `corsair serve` subprocess after /ready answers 200 (VmRSS and VmHWM of "
    "/proc/<pid>/status), no request served, index of synthetic copies of the catalog's models"
)


def synthetic_index(template: Path, out: Path, n_models: int, seed: int = 0) -> int:
    """Write at `out` an index of n_models synthetic models, spread round-robin over the
    categories of the index at `template`: model j of a category is a copy of the template's
    model j % count with small perturbations (the same array shapes and dtypes, so the same
    bytes, but no shared memory), with the template's extractor, G and scale, so a server with
    the template's settings serves it. n_models 0: an index with no categories. Returns the
    bytes of the models' arrays (xyz + local + global)."""
    names = sorted(store.read_manifest(template)["categories"])
    if not names:
        raise ValueError(f"{template} has no categories to copy")
    out.mkdir(parents=True, exist_ok=True)
    if n_models == 0:
        manifest = {"format": store.FORMAT, "categories": {}}
        (out / store.MANIFEST).write_text(json.dumps(manifest, indent=2))
        return 0
    rng = np.random.default_rng(seed)
    nbytes = 0
    for c, name in enumerate(names):
        count = len(range(c, n_models, len(names)))
        if count == 0:
            continue
        data = store.read_category(template, name)
        models = []
        for j in range(count):
            src = data.models[j % len(data.models)]
            xyz = src.xyz + rng.normal(0.0, 1e-4, src.xyz.shape)
            local = src.local * (1.0 + rng.normal(0.0, 1e-3, src.local.shape))
            glob = src.global_ + rng.normal(0.0, 1e-4, src.global_.shape)
            model = store.CadModel(
                f"synthetic-{name}-{j:06d}", name, f"synthetic:{src.cad_id}",
                xyz.astype(np.float32), local.astype(np.float32), glob.astype(np.float32),
                src.symmetry_classes,
            )  # fmt: skip
            nbytes += model.xyz.nbytes + model.local.nbytes + model.global_.nbytes
            models.append(model)
        cat = store.CategoryData(
            name, data.symmetry_classes, data.extractor, tuple(models), data.scale
        )
        store.write_category(out, cat)
    return nbytes


def process_memory_kib(pid: int) -> dict[str, int]:
    """VmRSS (resident now) and VmHWM (peak resident) of a process, KiB, from /proc (Linux)."""
    status = Path(f"/proc/{pid}/status").read_text()
    found = dict(re.findall(r"^(VmRSS|VmHWM):\s+(\d+) kB", status, flags=re.M))
    return {"rss_kib": int(found["VmRSS"]), "hwm_kib": int(found["VmHWM"])}


def slope_per_1k(models: Sequence[float], values: Sequence[float]) -> float:
    """The least-squares slope of values against models, per 1,000 models (two sizes: the
    difference quotient). Needs at least two distinct sizes."""
    if len(models) != len(values) or len(set(models)) < 2:
        raise ValueError("the slope needs values at two or more distinct catalog sizes")
    x = np.asarray(models, dtype=np.float64) / 1000.0
    return float(np.polyfit(x, np.asarray(values, dtype=np.float64), 1)[0])


def measure_memory(template: Path, sizes: Sequence[int]) -> dict:
    """For each catalog size, a synthetic index (synthetic_index) served by a fresh `corsair
    serve`, its memory read once /ready answers; and the MiB per 1,000 models, as slopes of
    resident (VmRSS), peak resident (VmHWM) and of the models' arrays alone."""
    rows = []
    with tempfile.TemporaryDirectory(prefix="corsair-bench-memory-") as tmp:
        for n in sizes:
            folder = Path(tmp) / f"n{n}"
            nbytes = synthetic_index(template, folder, n)
            with serving(folder) as (_url, pid):
                mem = process_memory_kib(pid)
            shutil.rmtree(folder)
            row = {"models": n, "rss_mib": mem["rss_kib"] / 1024, "hwm_mib": mem["hwm_kib"] / 1024}
            rows.append({**row, "arrays_mib": nbytes / 2**20})
    ns = [r["models"] for r in rows]

    def per_1k(key: str) -> float:
        return round(slope_per_1k(ns, [r[key] for r in rows]), 1)

    return {
        "method": MEMORY_METHOD,
        "template": str(template),
        "rows": [{k: v if k == "models" else round(v, 1) for k, v in r.items()} for r in rows],
        "rss_mib_per_1k_models": per_1k("rss_mib"),
        "hwm_mib_per_1k_models": per_1k("hwm_mib"),
        "arrays_mib_per_1k_models": per_1k("arrays_mib"),
    }


def measure_prepared(pipeline: Pipeline) -> dict:
    """What registering against a model derives from it and keeps (its symmetry split, KD-tree,
    distance field and ICP grid: `engine.prepare`), for every model of the pipeline's index: the
    Python-traced allocations per model (tracemalloc, which sees numpy's and scipy's buffers),
    and the distance fields' own bytes. The serving process holds this on top of the memory
    table, once each model has been registered against (it is built lazily)."""
    cads = list(pipeline.indexed_models())
    if not cads:
        return {"models": 0}
    tracemalloc.start()
    try:
        before = tracemalloc.get_traced_memory()[0]
        for cad, g in cads:
            pipeline.engine.prepare(cad, g)
        traced = tracemalloc.get_traced_memory()[0] - before
    finally:
        tracemalloc.stop()
    fields = [pipeline.engine.geometry.distance_field(cad).nbytes for cad, _ in cads]
    return {
        "models": len(cads),
        "traced_kib_per_model": round(traced / len(cads) / 1024, 1),
        "field_kib_median": round(float(np.median(fields)) / 1024, 1),
        "mib_per_1k_models": round(traced / len(cads) * 1000 / 2**20, 1),
    }

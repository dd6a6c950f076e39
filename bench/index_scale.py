"""Retrieval at catalog sizes far beyond the demo, on real encoded descriptors: every search kind of
index/search_index.py (flat, HNSW, IVF) built and searched as the service does, with build time,
ms per query, recall@10 against flat and memory, per catalog size.

    python -m bench.index_scale [--sizes 10000 100000 1000000] [--shapenet DIR] [--index DIR]

The real descriptors: the 140 ShapeNet shapes of --shapenet (70 chairs 03001627/, 70 tables
04379243/, .npy point clouds) encoded by the shipped extractors, and the demo catalog of --index
(`corsair index demo`, 300 models, already encoded); either is skipped with a message when absent.
A catalog of n models is grown from them by jittered copies: each copy is a real descriptor plus
isotropic Gaussian noise whose expected length is --jitter times the median distance between
real descriptors and their nearest other one (clipped at 0, as the histograms they hold). The
queries are 200 more such copies, not in the catalog. Latencies are medians over those single
queries; memory is the index serialised (descriptors, graph links, lists).
"""

import argparse
import os
import time
from pathlib import Path

import faiss
import numpy as np

from index import search_index
from index.search_index import SearchConfig

QUERIES = 200
K = 10
SHAPENET = {"chair": "03001627", "table": "04379243"}


def shapenet_descriptors(folder: Path) -> np.ndarray | None:
    """The global descriptors of the ShapeNet shapes under folder, by each category's shipped
    extractor at its catalog scale (service/catalog.py encode_models); None when absent."""
    if not all((folder / synset).is_dir() for synset in SHAPENET.values()):
        print(f"skipping ShapeNet: no {'/, '.join(SHAPENET.values())}/ under {folder}")
        return None
    from service.catalog import encode_models
    from service.factories import get_extractors
    from service.settings import Settings

    extractors = get_extractors(Settings())
    out = []
    for category, synset in SHAPENET.items():
        files = sorted((folder / synset).glob("*.npy"))
        items = [(p.stem, str(p), np.load(p).astype(np.float32)) for p in files]
        data = encode_models(category, items, extractors.for_category(category), 2)
        out += [m.global_ for m in data.models]
    return np.stack(out)


def demo_descriptors(index_dir: Path) -> np.ndarray | None:
    if not (index_dir / "manifest.json").is_file():
        print(f"skipping the demo catalog: no index at {index_dir} (`corsair index demo`)")
        return None
    from index.store import CadIndex

    cats = CadIndex.load(index_dir).categories.values()
    return np.stack([c.get(i).global_ for c in cats for i in c.cad_ids])


def jittered(real: np.ndarray, n: int, jitter: float, seed: int) -> np.ndarray:
    """n descriptors: the real ones first, then jittered copies of them (module docstring)."""
    gaps = np.linalg.norm(real[:, None] - real[None], axis=2)
    np.fill_diagonal(gaps, np.inf)
    sigma = jitter * float(np.median(gaps.min(1))) / np.sqrt(real.shape[1])
    rng = np.random.default_rng(seed)
    out = np.empty((n, real.shape[1]), np.float32)
    head = min(n, len(real)) if seed == 0 else 0
    out[:head] = real[:head]
    for start in range(head, n, 100_000):  # in blocks: the noise of 1M at once is 300 MB
        stop = min(n, start + 100_000)
        src = real[rng.integers(len(real), size=stop - start)]
        out[start:stop] = np.maximum(src + sigma * rng.normal(size=src.shape), 0.0)
    return out


def _search_ms(index, queries, config) -> tuple[float, np.ndarray]:
    times, labels = [], []
    for q in queries:
        start = time.perf_counter()
        _, idx = search_index.search(index, q[None], K, config, None, index.ntotal)
        times.append(1000 * (time.perf_counter() - start))
        labels.append(idx[0])
    return float(np.median(times)), np.stack(labels)


def measure(base: np.ndarray, queries: np.ndarray, kind, variants: list[SearchConfig]) -> list:
    """Rows (kind, parameters, build s, ms/query, labels, MiB) of one kind at base's size."""
    start = time.perf_counter()
    index = search_index.build(base, kind, variants[0])
    build_s = time.perf_counter() - start
    mib = search_index.nbytes(index) / 2**20
    rows = []
    for config in variants:
        ms, labels = _search_ms(index, queries, config)
        rows.append((kind, _describe(kind, config, index), build_s, ms, labels, mib))
    return rows


def _describe(kind, config: SearchConfig, index) -> str:
    if kind == "hnsw":
        return f"M {config.hnsw_m}, efC {config.hnsw_ef_construction}, ef {config.hnsw_ef_search}"
    if kind == "ivf":
        return f"nlist {faiss.extract_index_ivf(index).nlist}, nprobe {config.ivf_nprobe}"
    return "exact"


def recall(labels: np.ndarray, truth: np.ndarray) -> float:
    return float(np.mean([len(set(a) & set(t)) / K for a, t in zip(labels, truth, strict=True)]))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--sizes", type=int, nargs="+", default=[10_000, 100_000, 1_000_000])
    parser.add_argument("--shapenet", type=Path, default=Path("../shared/data/shapenet_pc15k"))
    parser.add_argument("--index", type=Path, default=Path(".cache/demo-index"))
    parser.add_argument("--jitter", type=float, default=0.5)
    parser.add_argument("--kinds", nargs="+", default=["flat", "hnsw", "ivf"])
    parser.add_argument("--ef-search", type=int, nargs="+", default=[64, 128])
    parser.add_argument("--nprobe", type=int, nargs="+", default=[16, 64])
    parser.add_argument("--hnsw-m", type=int, default=32)
    args = parser.parse_args()
    found = [shapenet_descriptors(args.shapenet), demo_descriptors(args.index)]
    real = [d for d in found if d is not None]
    if not real:
        raise SystemExit("no real descriptors: pass --shapenet or --index")
    real_all = np.concatenate(real)
    head = f"{os.cpu_count()} cores, faiss {faiss.__version__}, {len(real_all)} real descriptors"
    print(f"{head} of dim {real_all.shape[1]}, jitter {args.jitter}, k {K}, {QUERIES} queries\n")
    print("| models | index | parameters | build s | ms/query | recall@10 | MiB |")
    print("|---:|---|---|---:|---:|---:|---:|")
    queries = jittered(real_all, QUERIES, args.jitter, seed=1)
    variants = {
        "flat": [SearchConfig()],
        "hnsw": [SearchConfig(hnsw_m=args.hnsw_m, hnsw_ef_search=e) for e in args.ef_search],
        "ivf": [SearchConfig(ivf_nprobe=p) for p in args.nprobe],
    }
    for n in args.sizes:
        base = jittered(real_all, n, args.jitter, seed=0)
        truth = None
        for kind in ["flat", *[k for k in args.kinds if k != "flat"]]:
            for row in measure(base, queries, kind, variants[kind]):
                kind_, params, build_s, ms, labels, mib = row
                truth = labels if kind == "flat" else truth
                if kind == "flat" and "flat" not in args.kinds:
                    continue
                cells = [f"{n:,}", kind_, params, f"{build_s:.2f}", f"{ms:.3f}"]
                cells += [f"{recall(labels, truth):.3f}", f"{mib:.0f}"]
                print("| " + " | ".join(cells) + " |", flush=True)


if __name__ == "__main__":
    main()

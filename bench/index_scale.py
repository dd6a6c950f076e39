"""Retrieval at catalog sizes far beyond the demo: FAISS exact (flat) and approximate (IVF)
search over global descriptors, latency, throughput and the approximate index's recall@10.

    python -m bench.index_scale [--sizes 1000 10000 100000 1000000] [--dim 84]

Descriptors are synthetic, of the dimension of today's classical descriptor: a Gaussian mixture
(one cluster per 100 models, like families of similar shapes), queries a perturbed catalog entry.
Search cost depends on size and dimension; the approximate index's recall depends on how clustered
the data is, so read it as indicative. Latencies are medians over 200 single queries.
"""

import argparse
import os
import time

import faiss
import numpy as np

QUERIES = 200  # single-query latencies are the median over these
K = 10


def _latency_ms(index, queries: np.ndarray) -> float:
    times = []
    for q in queries:
        start = time.perf_counter()
        index.search(q[None], K)
        times.append(1000 * (time.perf_counter() - start))
    return float(np.median(times))


def _throughput(index, queries: np.ndarray) -> float:
    start = time.perf_counter()
    index.search(queries, K)
    return len(queries) / (time.perf_counter() - start)


def _ivf(base: np.ndarray, nprobe: int) -> faiss.Index:
    nlist = max(16, int(np.sqrt(len(base))))
    index = faiss.IndexIVFFlat(faiss.IndexFlatL2(base.shape[1]), base.shape[1], nlist)
    index.train(base[np.random.default_rng(1).choice(len(base), min(len(base), 50 * nlist))])
    index.add(base)
    index.nprobe = nprobe
    return index


def measure(n: int, dim: int, nprobe: int) -> dict:
    rng = np.random.default_rng(0)
    centres = rng.normal(size=(max(1, n // 100), dim))
    base = (centres[rng.integers(len(centres), size=n)] + 0.3 * rng.normal(size=(n, dim))).astype(
        np.float32
    )
    queries = (base[rng.choice(n, QUERIES)] + 0.1 * rng.normal(size=(QUERIES, dim))).astype(
        np.float32
    )
    flat = faiss.IndexFlatL2(dim)
    flat.add(base)
    _, truth = flat.search(queries, K)
    ivf = _ivf(base, nprobe)
    _, approx = ivf.search(queries, K)
    recall = np.mean([len(set(a) & set(t)) / K for a, t in zip(approx, truth, strict=True)])
    return {
        "n": n,
        "flat_ms": _latency_ms(flat, queries),
        "flat_qps_batch": _throughput(flat, queries),
        "ivf_ms": _latency_ms(ivf, queries),
        "ivf_qps_batch": _throughput(ivf, queries),
        "ivf_recall_at_10": float(recall),
        "memory_mb": base.nbytes / 2**20,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--sizes", type=int, nargs="+", default=[1_000, 10_000, 100_000, 1_000_000])
    parser.add_argument("--dim", type=int, default=84)
    parser.add_argument("--nprobe", type=int, default=32)
    args = parser.parse_args()
    print(f"{os.cpu_count()} cores, faiss {faiss.__version__}, dim {args.dim}, k {K}, "
          f"IVF-Flat nlist sqrt(n), nprobe {args.nprobe}\n")  # fmt: skip
    print("| models | flat ms/query | flat queries/s (batch) | IVF ms/query | IVF queries/s "
          "(batch) | IVF recall@10 | descriptors MB |")  # fmt: skip
    print("|---:|---:|---:|---:|---:|---:|---:|")
    for n in args.sizes:
        r = measure(n, args.dim, args.nprobe)
        cells = [f"{n:,}", f"{r['flat_ms']:.3f}", f"{r['flat_qps_batch']:,.0f}"]
        cells += [f"{r['ivf_ms']:.3f}", f"{r['ivf_qps_batch']:,.0f}"]
        cells += [f"{r['ivf_recall_at_10']:.2f}", f"{r['memory_mb']:.0f}"]
        print("| " + " | ".join(cells) + " |")


if __name__ == "__main__":
    main()

"""The FAISS index one category searches its global descriptors with: exact (flat) up to a size,
approximate (HNSW or IVF) above it, picked by `SearchConfig` (CORSAIR_CATALOG__SEARCH).

Every kind answers squared L2 distances computed exactly on the stored descriptors, and accepts a
FAISS IDSelector in its search parameters, so a snapshot (store.CategoryIndex) searches only its
own rows whatever the kind. HNSW and flat grow by appends alone; IVF is trained once on the rows
it is built with, and appends go to the trained lists (store.py retrains it when it has grown
`IVF_RETRAIN_GROWTH` times). The stored form (global.faiss) stays an IndexFlatL2: an approximate
index is built from it when a category is loaded.
"""

import math
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from typing import Literal

import faiss
import numpy as np

Kind = Literal["flat", "hnsw", "ivf"]
IVF_RETRAIN_GROWTH = 4  # an IVF index is rebuilt (retrained) past this many times its trained rows
IVF_TRAIN_PER_LIST = 64  # training rows per inverted list (a sample, at most every row)


@dataclass(frozen=True)
class SearchConfig:
    """How a category searches: `kind` "flat" (exact), "hnsw", "ivf", or "auto": flat up to
    `flat_max` models, `auto_kind` above. HNSW: `hnsw_m` links per node, `hnsw_ef_construction`
    and `hnsw_ef_search` (at least k is used) candidate lists. IVF: `ivf_nlist` lists (0: sqrt of
    the rows it is trained on), `ivf_nprobe` of them searched."""

    kind: Literal["auto", "flat", "hnsw", "ivf"] = "auto"
    flat_max: int = 30_000  # bench.index_scale: flat is under 1 ms up to here, 12 ms at 50k
    auto_kind: Literal["hnsw", "ivf"] = "ivf"  # builds 20x faster than HNSW at 1M, same recall
    hnsw_m: int = 32
    hnsw_ef_construction: int = 40
    hnsw_ef_search: int = 64
    ivf_nlist: int = 0
    ivf_nprobe: int = 16

    def kind_for(self, n: int) -> Kind:
        """The kind of index for a category of n models."""
        if self.kind != "auto":
            return self.kind
        return "flat" if n <= self.flat_max else self.auto_kind


_current = SearchConfig()
# OpenMP's threads for FAISS as the process started with them (OMP_NUM_THREADS, else the cores).
_BUILD_THREADS = faiss.omp_get_max_threads()


def configure(config: SearchConfig) -> None:
    """Make `config` the one categories built from now on use (process-wide; the service sets it
    from its settings before it loads the catalog)."""
    global _current
    _current = config


def one_thread() -> None:
    """Run this thread's FAISS calls on one OpenMP thread (OpenMP's setting is per thread).

    What a request asks of FAISS is one query, and what a delta asks one appended row; a second
    thread only adds its wake-up, a scheduler quantum on a busy machine: one IVF append at
    100,000 models took 8 ms with two threads against 0.01 ms with one, and a flat search of
    30,000 descriptors 1.1 against 0.5 ms (2 shared cores, loaded). Builds use every core."""
    faiss.omp_set_num_threads(1)


@contextmanager
def _all_cores() -> Iterator[None]:
    before = faiss.omp_get_max_threads()
    faiss.omp_set_num_threads(_BUILD_THREADS)
    try:
        yield
    finally:
        faiss.omp_set_num_threads(before)


def current() -> SearchConfig:
    return _current


def build(descriptors: np.ndarray, kind: Kind, config: SearchConfig) -> faiss.Index:
    """An index of `kind` over descriptors (n, D) float32, row r = FAISS label r."""
    with _all_cores():
        return _build(np.ascontiguousarray(descriptors, dtype=np.float32), kind, config)


def _build(descriptors: np.ndarray, kind: Kind, config: SearchConfig) -> faiss.Index:
    dim = descriptors.shape[1]
    if kind == "flat":
        index: faiss.Index = faiss.IndexFlatL2(dim)
    elif kind == "hnsw":
        index = faiss.IndexHNSWFlat(dim, config.hnsw_m)
        index.hnsw.efConstruction = config.hnsw_ef_construction
    elif kind == "ivf":
        index = _trained_ivf(descriptors, config)
    else:
        raise ValueError(f"unknown search index kind {kind!r}; available: flat, hnsw, ivf")
    index.add(descriptors)
    return index


def _trained_ivf(descriptors: np.ndarray, config: SearchConfig) -> faiss.Index:
    n, dim = descriptors.shape
    nlist = config.ivf_nlist or max(1, int(math.sqrt(n)))
    nlist = max(1, min(nlist, n))
    index = faiss.IndexIVFFlat(faiss.IndexFlatL2(dim), dim, nlist)
    index.cp.min_points_per_centroid = 1  # small catalogs train without FAISS's warning
    sample = min(n, IVF_TRAIN_PER_LIST * nlist)
    rows = np.random.default_rng(0).choice(n, sample, replace=False) if sample < n else None
    index.train(descriptors if rows is None else descriptors[np.sort(rows)])
    return index


def kind_of(index: faiss.Index) -> Kind:
    if isinstance(index, faiss.IndexHNSW):
        return "hnsw"
    if isinstance(index, faiss.IndexIVF):
        return "ivf"
    return "flat"


def params(
    index: faiss.Index, config: SearchConfig, sel: faiss.IDSelector | None, exact: bool = False
) -> faiss.SearchParameters:
    """The search parameters of `index`'s kind: the config's efSearch or nprobe, `sel` when
    given; `exact`: IVF probes every list (an exhaustive search)."""
    kind = kind_of(index)
    p: faiss.SearchParameters
    if kind == "hnsw":
        hnsw = faiss.SearchParametersHNSW()
        hnsw.efSearch = config.hnsw_ef_search
        p = hnsw
    elif kind == "ivf":
        ivf = faiss.SearchParametersIVF()
        ivf.nprobe = faiss.extract_index_ivf(index).nlist if exact else config.ivf_nprobe
        p = ivf
    else:
        p = faiss.SearchParameters()
    if sel is not None:
        p.sel = sel
    return p


def search(
    index: faiss.Index, query: np.ndarray, k: int, config: SearchConfig,
    sel: faiss.IDSelector | None, live: int,
) -> tuple[np.ndarray, np.ndarray]:  # fmt: skip
    """FAISS's (squared distances, labels), each (1, k), of query (1, D) among the selected rows
    (`live` of them). An approximate search that finds fewer than min(k, live) rows (a selector
    that hides the rows of the lists probed, a disconnected graph) is redone exactly, so a
    snapshot always gets as many hits as it holds models."""
    sq_dist, idx = index.search(query, k, params=params(index, config, sel))
    if (idx[0] >= 0).sum() >= min(k, live):
        return sq_dist, idx
    if isinstance(index, faiss.IndexHNSW):
        exact = faiss.downcast_index(index.storage)
        return exact.search(query, k, params=params(exact, config, sel))
    return index.search(query, k, params=params(index, config, sel, exact=True))


def nbytes(index: faiss.Index) -> int:
    """The index's size serialised: its memory, near enough (descriptors, links, lists)."""
    return int(faiss.serialize_index(index).nbytes)

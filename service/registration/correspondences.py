"""Putative correspondences of a query and its CAD models: nn_K of the local features (Eq. 10)
without constraints, plus, for a model with G >= 2 symmetry classes, one set per candidate part
mapping, each query part matched only within the CAD part it is mapped to (the paper's
symmetry-aided matching, Algorithm 1's parts). The kNN primitives are matching.py's.
"""

from collections.abc import Callable
from functools import partial

import numpy as np

from service.features.base import Features
from service.registration.matching import knn_with_distances, merge_nearest, pairs_of
from service.registration.symmetry import Segmentation, part_mappings
from service.workers import Workers

# One correspondence set of one model: (model m, set s, part mapping or None, pairs (P, 2) of
# (query index, CAD index)); the sets of all models in a row are what RANSAC screens.
Job = tuple[int, int, tuple[int, ...] | None, np.ndarray]


def match(
    query: Features,
    cads,
    query_splits,
    cad_split: Callable[[Features, int], Segmentation],
    k: int,
    workers: Workers,
) -> list[list]:
    """The correspondence sets of each model (cad, g) in `cads`. query_splits: for each
    symmetric g, a function that splits the query into g parts; cad_split(cad, g): a model's
    split (the engine's cached one). The query's splits and the feature searches of all models
    run on the workers together (the searches do not need the splits)."""
    cad_splits = [
        cad_split(cad, g) if g in query_splits else None for cad, g in cads
    ]  # fmt: skip
    parts = [  # each model's parts, as CAD indices; [None]: the whole model
        [None] if seg is None else [np.flatnonzero(seg.labels == i) for i in range(g)]
        for (_, g), seg in zip(cads, cad_splits, strict=True)
    ]  # fmt: skip

    # Every query point's k nearest in each CAD part, one search per part: a (query part,
    # CAD part) pair recurs across mappings, and 16 small searches (G = 4) cost twice as
    # much as 4 of every query point. The parts cover the model, so its k nearest overall
    # (the unconstrained set) are the k nearest of the parts' k nearest: no search of it.
    def search(local, c):
        return knn_with_distances(query.local, local if c is None else local[c], k)

    searches = [(cad.local, c) for (cad, _), cs in zip(cads, parts, strict=True) for c in cs]
    # The splits first: they take longest.
    tasks = list(query_splits.values()) + [partial(search, *job) for job in searches]
    done = workers.run(tasks)
    split_of = dict(zip(query_splits, done[: len(query_splits)], strict=True))
    found = iter(done[len(query_splits) :])
    return [
        model_sets(query, split_of.get(g), seg, cs, [next(found) for _ in cs], k)
        for (_, g), seg, cs in zip(cads, cad_splits, parts, strict=True)
    ]  # fmt: skip


def model_sets(query: Features, seg_q, seg_c, c_parts, found, k: int) -> list:
    """One model's correspondence sets from the searches `found` of its parts `c_parts`
    (seg_q and seg_c: the query's and the model's splits; None: no symmetry, one search
    of the whole model)."""
    rows = np.arange(len(query.local))
    if seg_c is None:
        return [(None, pairs_of(rows, found[0][0]))]
    g = len(c_parts)
    q_parts = [np.flatnonzero(seg_q.labels == i) for i in range(g)]
    in_part = [c[idx] for c, (idx, _) in zip(c_parts, found, strict=True)]
    everywhere = merge_nearest(in_part, [dist for _, dist in found], k)
    sets: list[tuple[tuple[int, ...] | None, np.ndarray]] = [(None, pairs_of(rows, everywhere))]
    part_pairs: dict[tuple[int, int], np.ndarray] = {}
    for m in part_mappings(seg_q.centres, seg_c.centres):
        for i in range(g):
            if (i, m[i]) not in part_pairs:
                part_pairs[i, m[i]] = pairs_of(q_parts[i], in_part[m[i]][q_parts[i]])
        pairs = [part_pairs[i, m[i]] for i in range(g)]
        sets.append((tuple(int(j) for j in m), np.concatenate(pairs)))
    return sets


def jobs_of(sets_of_models: list[list]) -> list[Job]:
    """Every model's correspondence sets (match's answer) in a row, as Jobs."""
    return [
        (m, s, mapping, pairs)
        for m, sets in enumerate(sets_of_models)
        for s, (mapping, pairs) in enumerate(sets)
    ]  # fmt: skip

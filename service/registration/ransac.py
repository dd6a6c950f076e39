"""A seeded RANSAC over 3-point correspondence samples, batched, its inner loops compiled
(kernels/ransac.py).

Why our own: Open3D's correspondence RANSAC is multi-threaded and gives different answers from
run to run; this one is bit-identical for a seed whatever the thread count, and batched so that
compiled loops, not Python, do the per-sample work. Hypotheses are pre-scored on a fixed subset
of correspondences, and only the most promising are scored on all of them.

Sampling is guided by Open3D's edge-length check. Between different instances of a category
only a few percent of feature matches are right. So almost every uniformly drawn triple fails
the check: 0.01-1% of them passed on real chairs. Drawing the second and third correspondence
among those whose distances to the ones already drawn agree on both sides makes every
hypothesis a candidate, for the same number of fits.
"""

import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from service.geometry.rigid import YawFit, kabsch
from service.registration.kernels import ransac as kernels


@dataclass(frozen=True)
class RansacParams:
    distance: float  # inlier threshold on |R src + p - dst|, in input units
    max_iterations: int = 1_000
    confidence: float = 0.999
    edge_similarity: float = 0.9  # each edge of a sampled triangle agrees to this ratio
    batch: int = 1_000
    prescore_size: int = 256  # correspondences used to rank hypotheses cheaply
    rescore_per_batch: int = 8  # hypotheses per batch scored on all correspondences
    refine_rounds: int = 3
    guided_tries: int = 16  # draws per sampled edge to find a length-compatible one; 0 = uniform
    min_edge: float = 2.0  # shortest sampled edge, in multiples of `distance` (a well-posed fit)
    keep: int = 16  # most-inlier distinct hypotheses returned besides the best, to verify
    distinct_deg: float = 10.0  # kept hypotheses differ in rotation by at least this


@dataclass(frozen=True)
class RansacResult:
    """Best hypothesis: ``dst ≈ rotation @ src + translation`` on the inlier correspondences."""

    found: bool
    rotation: np.ndarray  # (3, 3); meaningful only when found
    translation: np.ndarray  # (3,)
    inliers: np.ndarray  # (M,) bool
    iterations: int
    timed_out: bool = False  # stopped at the deadline, before the confidence or iteration cap
    # The `keep` most-inlier distinct hypotheses, most first, unrefined: (K, 3, 3), (K, 3), (K,).
    hypotheses: tuple[np.ndarray, np.ndarray, np.ndarray] = (
        np.zeros((0, 3, 3)), np.zeros((0, 3)), np.zeros(0, np.int64),
    )  # fmt: skip

    @property
    def n_inliers(self) -> int:
        return int(self.inliers.sum())

    @property
    def inlier_ratio(self) -> float:
        return self.n_inliers / max(len(self.inliers), 1)


def _valid_samples(src_tri: np.ndarray, dst_tri: np.ndarray, idx: np.ndarray, p: RansacParams):
    """Mask of samples with distinct indices, similar edge lengths and a non-degenerate triangle."""
    return kernels.valid_samples(src_tri, dst_tri, idx, p.edge_similarity, 0.01 * p.distance**2)


def _draw(both, n, m, rng, p: RansacParams) -> np.ndarray:
    """n index triples (n, 3): uniform, or guided (the failed ones repeat their first index and
    are dropped by _valid_samples). both: (m, 6) src and dst xyz of the correspondences."""
    if p.guided_tries <= 0:
        return rng.integers(0, m, size=(n, 3))
    first, second_tries, third_tries = _guided_numbers(rng, n, m, p)
    return _guided(both, first, second_tries, third_tries, p)


def _guided_numbers(rng, n: int, m: int, p: RansacParams):
    """The random numbers of n guided triples among m correspondences, in the order they are
    drawn: each triple's first index (n, 1), then the uniform tries (n, guided_tries) for the
    second and for the third."""
    return tuple(rng.integers(0, m, size=(n, cols)) for cols in (1, p.guided_tries, p.guided_tries))


def _guided(both, first, second_tries, third_tries, p: RansacParams) -> np.ndarray:
    """_draw's guided triples from its random numbers: the first index (n, 1) of each and the
    uniform tries (n, guided_tries) for the second and the third. A correspondence pair is
    compatible when the edge between them has the same length on both sides (to
    edge_similarity) and is not short (min_edge); in float32, as `both` holds them."""
    return kernels.guided_triples(
        both, first, second_tries, third_tries,
        np.float32(p.edge_similarity**2), np.float32((p.min_edge * p.distance) ** 2),
    )  # fmt: skip


class _Pairs:
    """Correspondences src[:, i] <-> dst[:, i], given as (3, S) float64 component rows (the
    kernels' loops over pairs are then SIMD loops), on which hypotheses' inliers are counted."""

    def __init__(self, src_rows: np.ndarray, dst_rows: np.ndarray):
        self.src = np.ascontiguousarray(src_rows, np.float64)
        self.dst = np.ascontiguousarray(dst_rows, np.float64)

    def count_inliers(self, rot: np.ndarray, trans: np.ndarray, threshold_sq: float):
        """Inlier counts (H,) of H hypotheses rot (H, 3, 3), trans (H, 3)."""
        rot, trans = np.ascontiguousarray(rot, np.float64), np.ascontiguousarray(trans, np.float64)
        return kernels.count_inliers(self.src, self.dst, rot, trans, threshold_sq)

    def inlier_mask(self, rot: np.ndarray, trans: np.ndarray, threshold_sq: float):
        """Which pairs (S,) one pose rot (3, 3), trans (3,) maps within the threshold."""
        rot, trans = np.ascontiguousarray(rot, np.float64), np.ascontiguousarray(trans, np.float64)
        return kernels.inlier_mask(self.src, self.dst, rot, trans, threshold_sq)


def _iterations_needed(inlier_ratio: float, confidence: float) -> float:
    """Samples needed to draw one all-inlier triple with the given confidence."""
    w3 = inlier_ratio**3
    if w3 <= 0.0:
        return np.inf
    if w3 >= 1.0:
        return 1.0
    return np.log(1.0 - confidence) / np.log(1.0 - w3)


def inlier_mask(src, dst, rot, trans, threshold_sq):
    """Which pairs (S,) one pose rot (3, 3), trans (3,) maps within the threshold."""
    return _Pairs(np.transpose(src), np.transpose(dst)).inlier_mask(rot, trans, threshold_sq)


Fit = Callable[[np.ndarray, np.ndarray], tuple[np.ndarray, np.ndarray]]


def ransac(
    src: np.ndarray,
    dst: np.ndarray,
    params: RansacParams,
    rng: np.random.Generator,
    fit: Fit = kabsch,
    deadline: float | None = None,
) -> RansacResult:
    """Robust rigid fit ``dst ≈ R @ src + p`` from putative correspondences src[i] <-> dst[i].

    src, dst: (M, 3) float, M >= 3. `fit` solves batches of samples (kabsch, or a constrained
    fit such as yaw-only). `deadline` (a time.perf_counter() value) stops sampling early.
    Deterministic for a given rng state, unless the deadline cuts it short.
    """
    search = RansacSearch(src, dst, params, rng, fit)
    search.run(params.max_iterations, deadline)
    return search.result()


class RansacSearch:
    """A RANSAC run that can be continued: `run(n)` samples until n hypotheses in all have been
    drawn (or the confidence is reached), and `result()` refines the best so far. A short run
    continued to a larger budget is one run with that budget drawn in two parts, so a screening
    round's samples are not drawn twice when a set goes on to the full budget."""

    def __init__(
        self, src, dst, params: RansacParams, rng: np.random.Generator, fit: Fit, index=None
    ):
        """Correspondences src[i] <-> dst[i] (M, 3); with index = (src_index, dst_index), the
        correspondences src[src_index[i]] <-> dst[dst_index[i]] instead (of_pairs)."""
        src, dst = np.asarray(src), np.asarray(dst)
        if index is None:
            if len(src) != len(dst) or len(src) < 3:
                raise ValueError(f"RANSAC needs >= 3 paired points; got {len(src)} and {len(dst)}")
            index = (np.arange(len(src)), np.arange(len(dst)))
        elif len(index[0]) != len(index[1]) or len(index[0]) < 3:
            raise ValueError(f"RANSAC needs >= 3 pairs; got {len(index[0])} and {len(index[1])}")
        # float32 points stay float32 for the guided draws' rows (`both`, whose edge checks
        # are float32), and are exact in the float64 of the fits.
        dtype = np.float32 if src.dtype == dst.dtype == np.float32 else np.float64
        gathered = kernels.gather_pairs(
            np.ascontiguousarray(src, dtype), np.ascontiguousarray(dst, dtype),
            np.ascontiguousarray(index[0], np.int64), np.ascontiguousarray(index[1], np.int64),
        )  # fmt: skip
        self.both, self.src, self.dst, src_rows, dst_rows = gathered
        self.params, self.rng, self.fit = params, rng, fit
        m = self.m = len(self.src)
        self.thr_sq = params.distance**2
        subset = rng.choice(m, size=min(m, params.prescore_size), replace=False)
        self.on_subset = _Pairs(src_rows[:, subset], dst_rows[:, subset])
        self.on_all = _Pairs(src_rows, dst_rows)
        self.best = (-1, np.eye(3), np.zeros(3))
        self.pool = _Pool(params.keep, params.distinct_deg)
        self.done, self.needed, self.timed_out = 0, np.inf, False
        self._result: RansacResult | None = None

    @classmethod
    def of_pairs(cls, src_points, dst_points, pairs, params, rng, fit) -> "RansacSearch":
        """A search over the correspondences src_points[j] <-> dst_points[i] of the (i, j)
        rows of pairs (P, 2), as the engine's matching gives them (query index, CAD index),
        gathered in one compiled pass."""
        return cls(src_points, dst_points, params, rng, fit, index=(pairs[:, 1], pairs[:, 0]))

    def run(self, max_iterations: int, deadline: float | None = None) -> None:
        """Sample until `max_iterations` hypotheses in all, the confidence, or the deadline."""
        p, src, dst = self.params, self.src, self.dst
        start = self.done
        while self.done < min(self.needed, max_iterations):
            if deadline is not None and self.done > start and time.perf_counter() > deadline:
                self.timed_out = True
                break
            n = min(p.batch, max_iterations - self.done)
            idx = _draw(self.both, n, self.m, self.rng, p)
            self._count(n, _fit_valid(src, dst, idx, p, self.fit)[1])

    def _count(self, n: int, fitted) -> None:
        """Take in a batch of n samples whose valid ones gave the hypotheses `fitted` (rot
        (H, 3, 3), trans (H, 3); None when none was valid)."""
        p = self.params
        self.done += n
        self._result = None
        if fitted is None:
            return
        rot, trans = fitted
        pre = self.on_subset.count_inliers(rot, trans, self.thr_sq)
        # The best distinct poses of the batch: copies of a strong pose would crowd out the rest.
        top = _distinct_top(rot, pre, p.rescore_per_batch, self.pool.cos_min, p.batch // 8)
        full = self.on_all.count_inliers(rot[top], trans[top], self.thr_sq)
        self.pool.add(rot[top], trans[top], full)
        k = int(np.argmax(full))
        if full[k] > self.best[0]:
            self.best = (int(full[k]), rot[top[k]], trans[top[k]])
            self.needed = _iterations_needed(self.best[0] / self.m, p.confidence)

    @property
    def found(self) -> bool:
        """Whether some hypothesis so far has the 3 inliers of a pose."""
        return self.best[0] >= 3

    @property
    def best_inliers(self) -> int:
        """The inliers of the most-inlier hypothesis so far (before refining)."""
        return max(self.best[0], 0)

    def hypotheses(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The kept runners-up so far (RansacResult.hypotheses), without refining the best."""
        return self.pool.best()

    def result(self) -> RansacResult:
        """The best hypothesis so far, refined on its inliers, and the kept runners-up."""
        if self._result is None:
            self._result = self._finish()
        return self._result

    def _finish(self) -> RansacResult:
        m, (_, rot, trans) = self.m, self.best
        if not self.found:
            none = np.zeros(m, bool)
            return RansacResult(False, np.eye(3), np.zeros(3), none, self.done, self.timed_out)
        rounds = self.params.refine_rounds
        rot, trans, inliers = _refine(
            self.src, self.dst, self.on_all, rot, trans, self.thr_sq, rounds, self.fit
        )
        return RansacResult(
            True, rot, trans, inliers, self.done, self.timed_out, self.pool.best()
        )  # fmt: skip


def run_together(
    searches: list[RansacSearch], max_iterations: int, deadline: float | None = None
) -> None:
    """search.run(max_iterations, deadline) for each of `searches`, with the same samples and
    poses (a test). When what is left of each run is at most one batch (the engine's screening
    round, its finalists' rest, a chair's three sets), their draws, checks and fits are one
    vectorised pass over all of them: per batch, numpy's fixed overhead was 1-2 ms, and a table
    screens 9 sets (27 with top_k=3). Each search still draws its random numbers from its own
    generator, in the order run() does, and scores its own hypotheses. (run() checks the
    deadline only between batches, so one batch never looks at it.)"""
    if not searches:
        return
    p, fit = searches[0].params, searches[0].fit
    together = p.guided_tries > 0 and all(
        s.params == p and s.fit is fit and max_iterations - s.done <= p.batch for s in searches
    )
    if not together:
        for s in searches:
            s.run(max_iterations, deadline)
        return
    # The samples each run would draw in its one batch (none when it is done or confident).
    running = [s for s in searches if s.done < min(s.needed, max_iterations)]
    if not running:
        return
    sizes = [max_iterations - s.done for s in running]
    offsets = np.cumsum([0] + [s.m for s in running[:-1]])
    both = np.concatenate([s.both for s in running])
    src = np.concatenate([s.src for s in running])
    dst = np.concatenate([s.dst for s in running])
    # Each search's random numbers from its own generator, as _draw draws them, as indices into
    # the concatenated correspondences.
    draws = [
        [part + o for part in _guided_numbers(s.rng, n, s.m, p)]
        for s, n, o in zip(running, sizes, offsets, strict=True)
    ]
    first, second_tries, third_tries = (np.concatenate(part) for part in zip(*draws, strict=True))
    idx = _guided(both, first, second_tries, third_tries, p)
    ok, fitted = _fit_valid(src, dst, idx, p, fit)
    if fitted is None:
        for s, n in zip(running, sizes, strict=True):
            s._count(n, None)
        return
    rot, trans = fitted
    # Each search's rows are its samples; its hypotheses are its valid ones, in order.
    counts = np.add.reduceat(ok, np.cumsum([0] + sizes[:-1]))
    for s, n, end, count in zip(running, sizes, np.cumsum(counts), counts, strict=True):
        s._count(n, None if count == 0 else (rot[end - count : end], trans[end - count : end]))


def _fit_valid(src, dst, idx, p: RansacParams, fit: Fit):
    """The valid samples (mask) among the index triples idx (n, 3) of src <-> dst, and their
    fitted poses (rot (H, 3, 3), trans (H, 3); None when none is valid)."""
    src_tri, dst_tri = np.take(src, idx, axis=0), np.take(dst, idx, axis=0)
    ok = _valid_samples(src_tri, dst_tri, idx, p)
    return ok, (fit(src_tri[ok], dst_tri[ok]) if ok.any() else None)


def _refine(src, dst, pairs: _Pairs, rot, trans, thr_sq, rounds, fit):
    """Re-fit on all inliers while that does not lose inliers (the usual RANSAC polish)."""
    rot, trans = np.ascontiguousarray(rot, np.float64), np.ascontiguousarray(trans, np.float64)
    frame = moments_frame(fit)
    if frame is not None:  # compiled, from the inliers' moments without gathering them
        return kernels.refine_pose(
            src, dst, pairs.src, pairs.dst, rot, trans, thr_sq, rounds, frame
        )  # fmt: skip
    inliers = pairs.inlier_mask(rot, trans, thr_sq)
    for _ in range(rounds):
        new_rot, new_trans = fit(src[inliers], dst[inliers])
        new_inliers = pairs.inlier_mask(new_rot, new_trans, thr_sq)
        if new_inliers.sum() < inliers.sum():
            break
        same = np.array_equal(new_inliers, inliers)
        rot, trans, inliers = new_rot, new_trans, new_inliers
        if same:  # the next round would fit the same inliers again: the same pose
            break
    return rot, trans, inliers


_RIGID = np.zeros((0, 3))


def moments_frame(fit) -> np.ndarray | None:
    """The compiled fits' `frame` of a fit they run from the pairs' moments (geometry.kernels.
    fit_from_moments): no rows for kabsch, YawFit.frame for a yaw about up; None for any other
    fit, which the Python loops call on the gathered pairs."""
    if fit is kabsch:
        return _RIGID
    if isinstance(fit, YawFit):
        return fit.frame
    return None


def _distinct_top(rot, score, k: int, cos_min: float, look: int) -> np.ndarray:
    """Indices of up to k highest-scoring rotations, each farther than arccos(cos_min) from
    every higher-scoring one kept (greedy; among the `look` best only)."""
    return kernels.distinct_top(np.ascontiguousarray(rot), score, k, cos_min, look)


class _Pool:
    """The `size` most-inlier hypotheses seen so far, one per rotation: a hypothesis within
    `distinct_deg` of one with more inliers is the same pose found again and is left out, so
    the runners-up of a strong wrong pose are other poses, not copies of it."""

    def __init__(self, size: int, distinct_deg: float):
        self.size, self.cos_min = size, np.cos(np.radians(distinct_deg))
        self.rot, self.trans = np.zeros((0, 3, 3)), np.zeros((0, 3))
        self.count = np.zeros(0, np.int64)

    def add(self, rot, trans, count) -> None:
        if self.size <= 0:
            return
        rot, trans = np.concatenate([self.rot, rot]), np.concatenate([self.trans, trans])
        count = np.concatenate([self.count, count])
        kept = _distinct_top(rot, count, self.size, self.cos_min, len(count))
        self.rot, self.trans, self.count = rot[kept], trans[kept], count[kept]

    def best(self):
        return self.rot, self.trans, self.count

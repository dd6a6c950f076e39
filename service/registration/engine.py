"""The registration engine: symmetry-aided feature matching, RANSAC, and SCD selection.

Feature-agnostic: it sees only points and their local features, so FPFH and the learned
encoder plug into the same code.
"""

import threading
import weakref
from dataclasses import dataclass, field, replace
from functools import partial

import numpy as np

from service.features.base import Features
from service.registration.geometry import kabsch, kabsch_about_axis
from service.registration.icp import icp_refine
from service.registration.matching import nn_k_pairs
from service.registration.ransac import RansacParams, ransac
from service.registration.scd import ChamferScorer
from service.registration.symmetry import Segmentation, part_mappings, segment
from service.timing import Stopwatch


@dataclass(frozen=True)
class EngineParams:
    k: int = 5  # nn_K: CAD neighbours per query point
    use_symmetry: bool = True
    symmetry_seeds: int = 32  # Algorithm 1's n
    symmetry_neighbours: int = 16  # feature-space neighbours clustered per seed
    ransac: RansacParams = field(default_factory=lambda: RansacParams(distance=0.045))
    screen_iterations: int = 2_000  # RANSAC budget per set in the screening round
    finalists: int = 3  # sets that go on to the full RANSAC budget
    icp_iterations: int = 20  # 0 turns the ICP polish off
    icp_distance: float = 0.06  # input units


@dataclass(frozen=True)
class Candidate:
    """The outcome of RANSAC on one set of putative correspondences."""

    mapping: tuple[int, ...] | None  # query part i <-> CAD part mapping[i]; None = unconstrained
    found: bool
    rotation: np.ndarray
    translation: np.ndarray
    scd: float
    n_correspondences: int
    n_inliers: int


@dataclass(frozen=True)
class RegisterOptions:
    """Per-call choices; everything else comes from EngineParams."""

    seed: int = 0
    refine: bool = True  # ICP polish (kept only when it lowers the SCD)
    up: np.ndarray | None = None  # (3,) unit gravity-up in the query frame: yaw-only search
    deadline: float | None = None  # time.perf_counter() value past which RANSAC stops


@dataclass(frozen=True)
class RegistrationResult:
    """``query ≈ rotation @ cad + translation``; `found` is False when no set gave a pose."""

    found: bool
    reason: str
    rotation: np.ndarray
    translation: np.ndarray
    scd: float  # mean query-to-posed-CAD nearest distance, input units (inf when not found)
    scd_before_refine: float
    used_symmetry: bool  # the winning correspondences were constrained to matching parts
    symmetry_classes: int
    n_correspondences: int
    n_inliers: int
    candidates: tuple[Candidate, ...]
    refined: bool = False  # the ICP polish was run and kept
    timed_out: bool = False  # RANSAC stopped at the deadline in at least one set
    timing_ms: dict[str, float] = field(default_factory=dict)  # match, ransac, refine

    @property
    def inlier_ratio(self) -> float:
        return self.n_inliers / max(self.n_correspondences, 1)


class SegmentationCache:
    """Segmentations of CAD models, computed once per (model, G) and reused across requests.

    Keyed by the identity of the model's feature array, held by a weak reference: when an index
    swap drops a model, its entry goes too. A CAD model's split uses a fixed seed, not the
    request's, so the cache cannot change an answer.
    """

    def __init__(self):
        self._entries: dict[tuple[int, int], tuple[weakref.ref, Segmentation]] = {}
        self._lock = threading.Lock()

    def get(self, feats: np.ndarray, g: int, compute) -> Segmentation:
        key = (id(feats), g)
        with self._lock:
            hit = self._entries.get(key)
        if hit is not None and hit[0]() is feats:
            return hit[1]
        seg = compute()
        with self._lock:
            drop = partial(self._drop, key)
            self._entries[key] = (weakref.ref(feats, drop), seg)
        return seg

    def _drop(self, key, _ref) -> None:
        with self._lock:
            self._entries.pop(key, None)


class RegistrationEngine:
    def __init__(self, params: EngineParams):
        self.params = params
        self._cad_segments = SegmentationCache()

    def _segment(self, feats: Features, g: int, rng) -> Segmentation:
        p = self.params
        return segment(feats.xyz, feats.local, g, p.symmetry_seeds, p.symmetry_neighbours, rng)

    def _cad_segment(self, cad: Features, g: int) -> Segmentation:
        compute = partial(self._segment, cad, g, np.random.default_rng([g, len(cad.xyz)]))
        return self._cad_segments.get(cad.local, g, compute)

    def correspondence_sets(
        self, query: Features, cad: Features, g: int, rng, query_segmentation=None
    ):
        """nn_K pairs without constraints, plus one constrained set per candidate part mapping.

        query_segmentation: the query's split into g parts, when the caller has it already.
        """
        k = self.params.k
        sets: list[tuple[tuple[int, ...] | None, np.ndarray]] = [
            (None, nn_k_pairs(query.local, cad.local, k))
        ]
        if not self.params.use_symmetry or g < 2:
            return sets
        seg_q = query_segmentation or self._segment(query, g, rng)
        seg_c = self._cad_segment(cad, g)
        q_parts = [np.flatnonzero(seg_q.labels == i) for i in range(g)]
        c_parts = [np.flatnonzero(seg_c.labels == i) for i in range(g)]
        # A (query part, CAD part) pair recurs across mappings (twice for G = 4): search it once.
        part_pairs: dict[tuple[int, int], np.ndarray] = {}
        for m in part_mappings(seg_q.centres, seg_c.centres):
            for i in range(g):
                if (i, m[i]) not in part_pairs:
                    part_pairs[i, m[i]] = nn_k_pairs(
                        query.local, cad.local, k, q_parts[i], c_parts[m[i]]
                    )
            pairs = [part_pairs[i, m[i]] for i in range(g)]
            sets.append((tuple(int(j) for j in m), np.concatenate(pairs)))
        return sets

    def _solve(self, query, cad, mapping, pairs, scorer, seed, params, opts, fit):
        rng = np.random.default_rng(seed)
        if len(pairs) < 3:
            return Candidate(mapping, False, np.eye(3), np.zeros(3), np.inf, len(pairs), 0), False
        src, dst = cad.xyz[pairs[:, 1]], query.xyz[pairs[:, 0]]
        fit_result = ransac(src, dst, params, rng, fit=fit, deadline=opts.deadline)
        r, t = fit_result.rotation, fit_result.translation
        scd = scorer.scd(query.xyz, r, t) if fit_result.found else np.inf
        n_inliers = fit_result.n_inliers
        return (
            Candidate(mapping, fit_result.found, r, t, scd, len(pairs), n_inliers),
            fit_result.timed_out,
        )

    def _solve_all(self, query, cads, jobs, scorers, opts, fit):
        """RANSAC on every (model, set) job: a short screening run each, then the full budget
        for the `finalists` jobs whose screening pose has the lowest SCD, whichever model they
        belong to. A job keeps its RNG stream across both rounds, so its full run repeats the
        screening samples and can only do better."""
        p, full = self.params, self.params.ransac
        timed_out = False

        def solve(i, params):
            nonlocal timed_out
            m, s, mapping, pairs = jobs[i]
            seed = [opts.seed, m, 1 + s]
            cand, late = self._solve(
                query, cads[m][0], mapping, pairs, scorers[m], seed, params, opts, fit
            )
            timed_out |= late
            return cand

        if len(jobs) <= p.finalists or p.screen_iterations >= full.max_iterations:
            return [solve(i, full) for i in range(len(jobs))], timed_out
        quick = replace(full, max_iterations=p.screen_iterations)
        results = [solve(i, quick) for i in range(len(jobs))]
        for i in sorted(range(len(jobs)), key=lambda i: results[i].scd)[: p.finalists]:
            results[i] = solve(i, full)
        return results, timed_out

    def register(
        self, query: Features, cad: Features, g: int, seed: int = 0, **options
    ) -> RegistrationResult:
        """Pose of one CAD model in the query frame, picked by the lowest SCD d(X, R Y + p).

        `options` are the fields of RegisterOptions other than seed (refine, up, deadline).
        """
        results, timing_ms = self.register_many(query, [(cad, g)], seed, **options)
        return replace(results[0], timing_ms=timing_ms)

    def register_many(
        self, query: Features, cads: list[tuple[Features, int]], seed: int = 0, **options
    ) -> tuple[list[RegistrationResult], dict[str, float]]:
        """Register the query against several CAD models (each with its G) at once.

        The RANSAC budget is shared: every correspondence set of every model is screened, and
        the full budget goes to the most promising sets overall. Only the model whose pose has
        the lowest SCD gets the ICP polish. Returns one result per model and the stage timings.
        """
        opts = RegisterOptions(seed=seed, **options)
        fit = kabsch if opts.up is None else partial(kabsch_about_axis, up=opts.up)
        clock = Stopwatch()
        # Match local features, with and without the symmetry-aided part constraints.
        jobs, query_splits = [], {}
        for m, (cad, g) in enumerate(cads):
            if self.params.use_symmetry and g >= 2 and g not in query_splits:
                query_splits[g] = self._segment(query, g, np.random.default_rng([seed, g]))
            sets = self.correspondence_sets(query, cad, g, None, query_splits.get(g))
            jobs += [(m, s, mapping, pairs) for s, (mapping, pairs) in enumerate(sets)]
        clock.lap("match")
        # RANSAC on every set; score each pose by the single-direction Chamfer distance.
        scorers = [ChamferScorer(cad.xyz) for cad, _ in cads]
        candidates, timed_out = self._solve_all(query, cads, jobs, scorers, opts, fit)
        clock.lap("ransac")
        results = [
            _best_of(
                tuple(c for (jm, *_), c in zip(jobs, candidates, strict=True) if jm == m),
                g, timed_out,
            )
            for m, (_, g) in enumerate(cads)
        ]  # fmt: skip
        # Polish the overall best with ICP; keep it only when it lowers the SCD.
        winner = min(range(len(cads)), key=lambda m: results[m].scd)
        if opts.refine and self.params.icp_iterations > 0 and results[winner].found:
            results[winner] = self._polish(
                query, cads[winner][0], scorers[winner], results[winner], fit
            )
        clock.lap("refine")
        return results, clock.ms

    def _polish(self, query, cad, scorer, result, fit) -> RegistrationResult:
        r2, t2 = icp_refine(
            query.xyz, cad.xyz, scorer, result.rotation, result.translation,
            self.params.icp_distance, self.params.icp_iterations, fit,
        )  # fmt: skip
        scd2 = scorer.scd(query.xyz, r2, t2)
        if scd2 >= result.scd:
            return result
        return replace(result, rotation=r2, translation=t2, scd=scd2, refined=True)


def _best_of(candidates: tuple[Candidate, ...], g: int, timed_out: bool) -> RegistrationResult:
    """The lowest-SCD pose among one model's correspondence sets (before any ICP)."""
    found = [c for c in candidates if c.found]
    if not found:
        reason = "RANSAC found no consistent 3-point hypothesis"
        return _failed(candidates, g, reason, timed_out, {})
    best = min(found, key=lambda c: c.scd)
    return RegistrationResult(
        True, "", best.rotation, best.translation, best.scd, best.scd,
        best.mapping is not None, g, best.n_correspondences, best.n_inliers, candidates,
        False, timed_out,
    )  # fmt: skip


def _failed(candidates, g, reason, timed_out, timing_ms) -> RegistrationResult:
    nan = np.full(3, np.nan)
    return RegistrationResult(
        False, reason, np.full((3, 3), np.nan), nan, np.inf, np.inf, False, g, 0, 0, candidates,
        False, timed_out, timing_ms,
    )  # fmt: skip

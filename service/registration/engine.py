"""The registration engine: symmetry-aided feature matching, RANSAC, and SCD selection.

Feature-agnostic: it sees only points and their local features, so FPFH and the learned
encoder plug into the same code.
"""

from dataclasses import dataclass, field, replace
from functools import partial

import numpy as np

from service.features.base import Features
from service.registration.geometry import kabsch, kabsch_about_axis
from service.registration.icp import icp_refine
from service.registration.matching import nn_k_pairs
from service.registration.ransac import RansacParams, ransac
from service.registration.scd import ChamferScorer
from service.registration.symmetry import part_mappings, segment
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


class RegistrationEngine:
    def __init__(self, params: EngineParams):
        self.params = params

    def correspondence_sets(self, query: Features, cad: Features, g: int, rng):
        """nn_K pairs without constraints, plus one constrained set per candidate part mapping."""
        k = self.params.k
        sets: list[tuple[tuple[int, ...] | None, np.ndarray]] = [
            (None, nn_k_pairs(query.local, cad.local, k))
        ]
        if not self.params.use_symmetry or g < 2:
            return sets
        p = self.params
        seg_q = segment(query.xyz, query.local, g, p.symmetry_seeds, p.symmetry_neighbours, rng)
        seg_c = segment(cad.xyz, cad.local, g, p.symmetry_seeds, p.symmetry_neighbours, rng)
        q_parts = [np.flatnonzero(seg_q.labels == i) for i in range(g)]
        c_parts = [np.flatnonzero(seg_c.labels == i) for i in range(g)]
        for m in part_mappings(seg_q.centres, seg_c.centres):
            pairs = [
                nn_k_pairs(query.local, cad.local, k, q_parts[i], c_parts[m[i]]) for i in range(g)
            ]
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

    def _solve_all(self, query, cad, sets, scorer, opts, fit):
        """RANSAC on every set: a short screening run each, then the full budget for the sets
        whose screening pose has the lowest SCD. A set keeps its RNG stream across both rounds,
        so its full run repeats the screening samples and can only do better."""
        p, full = self.params, self.params.ransac
        timed_out = False

        def solve(i, params):
            nonlocal timed_out
            mapping, pairs = sets[i]
            seed = [opts.seed, 1 + i]
            cand, late = self._solve(query, cad, mapping, pairs, scorer, seed, params, opts, fit)
            timed_out |= late
            return cand

        if len(sets) <= p.finalists or p.screen_iterations >= full.max_iterations:
            return tuple(solve(i, full) for i in range(len(sets))), timed_out
        quick = replace(full, max_iterations=p.screen_iterations)
        results = [solve(i, quick) for i in range(len(sets))]
        for i in sorted(range(len(sets)), key=lambda i: results[i].scd)[: p.finalists]:
            results[i] = solve(i, full)
        return tuple(results), timed_out

    def register(
        self, query: Features, cad: Features, g: int, seed: int = 0, **options
    ) -> RegistrationResult:
        """Pose of the CAD model in the query frame, picked by the lowest SCD d(X, R Y + p).

        `options` are the fields of RegisterOptions other than seed (refine, up, deadline).
        """
        opts = RegisterOptions(seed=seed, **options)
        fit = kabsch if opts.up is None else partial(kabsch_about_axis, up=opts.up)
        clock = Stopwatch()
        # Match local features, with and without the symmetry-aided part constraints.
        sets = self.correspondence_sets(query, cad, g, np.random.default_rng([seed, 0]))
        clock.lap("match")
        # RANSAC on every set; score each pose by the single-direction Chamfer distance.
        scorer = ChamferScorer(cad.xyz)
        candidates, timed_out = self._solve_all(query, cad, sets, scorer, opts, fit)
        clock.lap("ransac")
        found = [c for c in candidates if c.found]
        if not found:
            reason = "RANSAC found no consistent 3-point hypothesis"
            return _failed(candidates, g, reason, timed_out, clock.ms)
        best = min(found, key=lambda c: c.scd)
        # Polish with ICP; keep it only when it lowers the SCD.
        rot, trans, scd, refined = best.rotation, best.translation, best.scd, False
        if opts.refine and self.params.icp_iterations > 0:
            r2, t2 = icp_refine(
                query.xyz, cad.xyz, scorer, rot, trans, self.params.icp_distance,
                self.params.icp_iterations, fit,
            )  # fmt: skip
            scd2 = scorer.scd(query.xyz, r2, t2)
            if scd2 < scd:
                rot, trans, scd, refined = r2, t2, scd2, True
        clock.lap("refine")
        return RegistrationResult(
            True, "", rot, trans, scd, best.scd, best.mapping is not None, g,
            best.n_correspondences, best.n_inliers, candidates, refined, timed_out, clock.ms,
        )  # fmt: skip


def _failed(candidates, g, reason, timed_out, timing_ms) -> RegistrationResult:
    nan = np.full(3, np.nan)
    return RegistrationResult(
        False, reason, np.full((3, 3), np.nan), nan, np.inf, np.inf, False, g, 0, 0, candidates,
        False, timed_out, timing_ms,
    )  # fmt: skip

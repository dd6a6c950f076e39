"""The registration engine: symmetry-aided feature matching, RANSAC, geometric verification,
and SCD selection.

Feature-agnostic: it sees only points and their local features, so FPFH and the learned
encoder plug into the same code.
"""

import time
from dataclasses import dataclass, field, replace
from functools import partial

import numpy as np

from service.features.base import Features
from service.geometry.distance import ChamferScorer, DistanceField
from service.geometry.rigid import (
    kabsch,
    kabsch_about_axis,
    principal_axes_poses,
    principal_frame,
    rotation_error_deg,
    swept_about_axes,
    yaw_poses,
)
from service.model_cache import ModelCache
from service.registration.icp import icp_refine
from service.registration.matching import (
    knn_with_distances,
    merge_nearest,
    pairs_of,
)
from service.registration.ransac import RansacParams, RansacSearch, inlier_mask, run_together
from service.registration.symmetry import Segmentation, part_mappings, segment
from service.timing import Stopwatch
from service.workers import Workers


@dataclass(frozen=True)
class EngineParams:
    k: int = 5  # nn_K: CAD neighbours per query point
    use_symmetry: bool = True
    symmetry_seeds: int = 32  # Algorithm 1's n
    symmetry_neighbours: int = 16  # feature-space neighbours clustered per seed
    ransac: RansacParams = field(default_factory=lambda: RansacParams(distance=0.045))
    screen_iterations: int = 250  # RANSAC budget per set in the screening round
    finalists: int = 3  # sets that go on to the full RANSAC budget
    icp_iterations: int = 20  # 0 turns the ICP polish off
    icp_distance: float = 0.06  # input units
    verify_poses: int = 4  # RANSAC hypotheses (over all sets and models) checked on the geometry
    verify_points: int = 256  # query points of the coarse geometric score and the short ICP
    verify_icp_iterations: int = 10  # the short ICP of each verified pose (when refining)
    field_cell: float = 0.03  # distance-field grid step, input units (about one voxel)
    principal_axes: bool = True  # verify the 24 principal-axes poses too (with `up`: yaws)
    up_yaws: int = 12  # with `up`: that many evenly spaced yaws instead (0 = none)
    principal_axes_sweep: int = 1  # > 1: also those poses turned by 90/sweep deg steps
    other_poses: int = 2  # distinct runner-up poses of each model returned beside its best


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
    # Its screening pose was not among the finalists': no exact SCD and no pose here (found is
    # False), though its hypotheses were verified with everyone's.
    screened_out: bool = False


@dataclass(frozen=True)
class PoseHypothesis:
    """A runner-up pose of one CAD model: ``query ≈ rotation @ cad + translation``."""

    rotation: np.ndarray
    translation: np.ndarray
    scd: float  # as RegistrationResult.scd; not ICP-polished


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
    timed_out: bool = False  # the deadline stopped RANSAC in a set, or skipped verification
    timing_ms: dict[str, float] = field(default_factory=dict)  # match, ransac, verify, refine
    # The model's next-best poses by SCD, each at least ransac.distinct_deg from the best and
    # from each other: between different instances the right pose is often the runner-up, and
    # a caller that can tell them apart (gravity, other views of the object) can pick it.
    other_poses: tuple[PoseHypothesis, ...] = ()

    @property
    def inlier_ratio(self) -> float:
        return self.n_inliers / max(self.n_correspondences, 1)


class RegistrationEngine:
    def __init__(self, params: EngineParams, threads: int = 1):
        """threads: how many of a request's independent pieces run at once (workers.py); the
        answers are the same for any number."""
        self.params = params
        self.workers = Workers.shared(threads)
        self._cad_segments = ModelCache()
        self._cad_scorers = ModelCache()

    def _segment(self, feats: Features, g: int, rng) -> Segmentation:
        p = self.params
        return segment(feats.xyz, feats.local, g, p.symmetry_seeds, p.symmetry_neighbours, rng)

    def _cad_segment(self, cad: Features, g: int) -> Segmentation:
        compute = partial(self._segment, cad, g, np.random.default_rng([g, len(cad.xyz)]))
        return self._cad_segments.get(cad.local, g, compute)

    def _scorer(self, cad: Features) -> ChamferScorer:
        # Keyed by the feature array, which the scorer does not hold (it holds the points):
        # a value that held its own key would keep it alive, and the entry would never go.
        return self._cad_scorers.get(cad.local, 0, partial(ChamferScorer, cad.xyz))

    def _truncate(self) -> float:
        return 2.0 * self.params.icp_distance  # beyond ICP's reach, a point is simply unmatched

    def prepare(self, cad: Features, g: int) -> None:
        """Compute what registering against this model derives from it (its split into g parts,
        its KD-tree, distance field and the ICP steps' grid) now, instead of in its first
        request."""
        if self.params.use_symmetry and g >= 2:
            self._cad_segment(cad, g)
        self.distance_field(cad)
        if self.params.icp_iterations > 0:
            self._scorer(cad).bounded(self.params.icp_distance)

    def distance_field(self, cad: Features) -> DistanceField:
        """The model's truncated distance field (verification, re-ranking), cached with it."""
        return self._scorer(cad).field(self.params.field_cell, self._truncate())

    def correspondence_sets(
        self, query: Features, cad: Features, g: int, rng, query_segmentation=None
    ):
        """nn_K pairs without constraints, plus one constrained set per candidate part mapping.

        query_segmentation: the query's split into g parts, when the caller has it already.
        """
        splits = {}
        if self.params.use_symmetry and g >= 2:
            given = query_segmentation
            splits[g] = partial(self._segment, query, g, rng) if given is None else lambda: given
        return self._match(query, [(cad, g)], splits)[0]

    def _match(self, query: Features, cads, query_splits) -> list[list]:
        """correspondence_sets of each model (cad, g) in `cads`. query_splits: for each symmetric
        g, a function that splits the query into g parts. The query's splits and the feature
        searches of all models run on the workers together (the searches do not need the
        splits)."""
        k = self.params.k
        cad_splits = [
            self._cad_segment(cad, g) if g in query_splits else None for cad, g in cads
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
        done = self.workers.run(tasks)
        split_of = dict(zip(query_splits, done[: len(query_splits)], strict=True))
        found = iter(done[len(query_splits) :])
        return [
            self._sets(query, split_of.get(g), seg, cs, [next(found) for _ in cs])
            for (_, g), seg, cs in zip(cads, cad_splits, parts, strict=True)
        ]  # fmt: skip

    def _sets(self, query: Features, seg_q, seg_c, c_parts, found) -> list:
        """One model's correspondence sets from the searches `found` of its parts `c_parts`
        (seg_q and seg_c: the query's and the model's splits; None: no symmetry, one search
        of the whole model)."""
        rows = np.arange(len(query.local))
        if seg_c is None:
            return [(None, pairs_of(rows, found[0][0]))]
        g = len(c_parts)
        q_parts = [np.flatnonzero(seg_q.labels == i) for i in range(g)]
        in_part = [c[idx] for c, (idx, _) in zip(c_parts, found, strict=True)]
        everywhere = merge_nearest(in_part, [dist for _, dist in found], self.params.k)
        sets: list[tuple[tuple[int, ...] | None, np.ndarray]] = [(None, pairs_of(rows, everywhere))]
        part_pairs: dict[tuple[int, int], np.ndarray] = {}
        for m in part_mappings(seg_q.centres, seg_c.centres):
            for i in range(g):
                if (i, m[i]) not in part_pairs:
                    part_pairs[i, m[i]] = pairs_of(q_parts[i], in_part[m[i]][q_parts[i]])
            pairs = [part_pairs[i, m[i]] for i in range(g)]
            sets.append((tuple(int(j) for j in m), np.concatenate(pairs)))
        return sets

    def _solve_all(self, query, cads, jobs, scorers, opts, fit, sub):
        """RANSAC on every (model, set) job: a short screening run each, then the full budget
        for the `finalists` jobs whose screening pose fits the query best, whichever model they
        belong to. A finalist's run continues its screening run (RansacSearch), so its
        screening samples count towards the full budget and it can only do better.

        The screening ranks each set's refined pose by the coarse score verification uses (the
        truncated SCD of the query subsample `sub`, looked up in the model's distance field):
        most sets are screened out, and their exact SCDs took about 10% of a table's RANSAC.
        (Ranking the unrefined poses saved as much again, but lost 1-2 table cases per cell
        of `corsair eval`.) Only the finalists, and for a model with none of them its best
        screened set, get the exact SCD; the others are reported as screened out, and their
        hypotheses still go to verification. Returns each job's candidate, its kept hypotheses
        (None when it found none) and whether the deadline cut RANSAC short."""
        p, budget = self.params, self.params.ransac.max_iterations

        def start(job) -> RansacSearch | None:
            m, s, _, pairs = job
            if len(pairs) < 3:
                return None
            rng = np.random.default_rng([opts.seed, m, 1 + s])
            return RansacSearch.of_pairs(cads[m][0].xyz, query.xyz, pairs, p.ransac, rng, fit)

        searches = self.workers.map(start, jobs)

        def finish(i) -> Candidate:
            m, _, mapping, pairs = jobs[i]
            search = searches[i]
            if search is None or not search.found:
                return Candidate(mapping, False, np.eye(3), np.zeros(3), np.inf, len(pairs), 0)
            fit_result = search.result()
            r, t = fit_result.rotation, fit_result.translation
            scd = scorers[m].scd(query.xyz, r, t)
            return Candidate(mapping, True, r, t, scd, len(pairs), fit_result.n_inliers)

        def screen(i) -> float:  # after the screening round ran (run_together)
            search = searches[i]
            if search is None or not search.found:
                return np.inf
            fit_result = search.result()
            rot, trans = fit_result.rotation, fit_result.translation
            field = self.distance_field(cads[jobs[i][0]][0])
            return float(field.mean_distance(sub, rot[None], trans[None])[0])

        everyone, live = range(len(jobs)), [s for s in searches if s is not None]
        if len(jobs) <= p.finalists or p.screen_iterations >= budget:
            self._run_together(live, budget, opts.deadline)
            results = self.workers.map(finish, everyone)
        else:
            self._run_together(live, p.screen_iterations, opts.deadline)
            coarse = self.workers.map(screen, everyone)
            finalists = sorted(everyone, key=lambda i: coarse[i])[: p.finalists]
            going_on = [searches[i] for i in finalists if searches[i] is not None]
            self._run_together(going_on, budget, opts.deadline)
            scored = set(finalists)
            for m in {jm for jm, *_ in jobs} - {jobs[i][0] for i in finalists}:
                scored.add(min((i for i in everyone if jobs[i][0] == m), key=lambda i: coarse[i]))
            results = self.workers.map(
                lambda i: finish(i) if i in scored else self._screened_out(jobs[i], searches[i]),
                everyone,
            )
        pools = [s.hypotheses() if s is not None and s.found else None for s in searches]
        timed_out = any(s.timed_out for s in live)
        return results, pools, timed_out

    def _run_together(self, searches: list[RansacSearch], budget: int, deadline) -> None:
        """run_together on the workers: the searches in one group per thread, the groups about
        equal in correspondences (what a batch's work scales with). A search's samples and
        poses are the same in any group (run_together's), so the grouping changes no answer."""
        sizes, group_of = [0] * self.workers.threads, {}
        for i in sorted(range(len(searches)), key=lambda i: -searches[i].m):  # largest first
            group_of[i] = sizes.index(min(sizes))
            sizes[group_of[i]] += searches[i].m
        groups = [
            [s for i, s in enumerate(searches) if group_of[i] == g] for g in range(len(sizes))
        ]
        self.workers.map(
            lambda group: run_together(group, budget, deadline), [g for g in groups if g]
        )

    @staticmethod
    def _screened_out(job, search) -> Candidate:
        """A set that did not reach the final round: its inliers, no pose or exact SCD."""
        _, _, mapping, pairs = job
        n_inliers = 0 if search is None else search.best_inliers
        rot, trans = _no_pose()
        return Candidate(
            mapping, False, rot, trans, np.inf, len(pairs), n_inliers, screened_out=True
        )

    def _with_principal_axes(self, query, cads, jobs, pools, up) -> list:
        """Each model's unconstrained set also proposes feature-free poses, so that verification
        weighs them like RANSAC's: the 24 principal-axes poses (geometry.principal_axes_poses),
        or with `up`, whose poses must keep the model upright, `up_yaws` yaws about it
        (geometry.yaw_poses). Their inlier count is -1 until one is picked (counting them all on
        every pair costs more than the rest of verification)."""
        pools, p = list(pools), self.params
        frame = principal_frame(query.xyz) if up is None else None  # the query's, once
        for j, (m, _, mapping, pairs) in enumerate(jobs):
            if mapping is not None or len(pairs) < 3:
                continue
            if frame is None:
                rot, trans = yaw_poses(query.xyz, cads[m][0].xyz, up, p.up_yaws)
            else:
                rot, trans = principal_axes_poses(query.xyz, cads[m][0].xyz, frame)
                if p.principal_axes_sweep > 1:
                    more = swept_about_axes(rot, trans, *frame, p.principal_axes_sweep)
                    rot = np.concatenate([rot, more[0]])
                    trans = np.concatenate([trans, more[1]])
            count = np.full(len(rot), -1, np.int64)
            if pools[j] is not None:
                rot = np.concatenate([pools[j][0], rot])
                trans = np.concatenate([pools[j][1], trans])
                count = np.concatenate([pools[j][2], count])
            pools[j] = (rot, trans, count)
        return pools

    def _verify(self, query, cads, jobs, pools, scorers, opts, fit, sub):
        """Geometric verification of the RANSAC hypotheses, one extra candidate per pick.

        RANSAC ranks poses by feature inliers. Between different instances that often favours a
        wrong pose (a chair half-turned, back in front) while a right one is among the
        runners-up, and after ICP the right one scores the lower SCD. So every kept hypothesis
        of every set is scored by the truncated SCD of a query subsample, looked up in its
        model's distance field; the `verify_poses` best, one per rotation (within
        `ransac.distinct_deg` of a better one of the same model: the same pose), get a short ICP
        on the subsample when refining, and are scored by the exact SCD like the sets' own
        poses. Returns one entry per job (its best pick; None when none was), and
        whether it was skipped because the request's deadline had passed."""
        p = self.params
        picks: list[Candidate | None] = [None] * len(jobs)
        if p.verify_poses <= 0:
            return picks, False
        if opts.deadline is not None and time.perf_counter() > opts.deadline:
            return picks, True  # out of time: RANSAC's own poses only
        thr_sq = p.ransac.distance**2
        same = p.ransac.distinct_deg  # nearer rotations of one model are one pose
        scored = []  # (coarse SCD, job, hypothesis)

        def coarse(j):
            field = self.distance_field(cads[jobs[j][0]][0])
            return field.mean_distance(sub, pools[j][0], pools[j][1])

        pooled = [j for j, pool in enumerate(pools) if pool is not None and len(pool[0])]
        for j, scores in zip(pooled, self.workers.map(coarse, pooled), strict=True):
            scored += [(float(c), j, h) for h, c in enumerate(scores)]
        scored.sort(key=lambda x: x[:2])
        chosen: list[tuple[int, int]] = []  # (job, hypothesis) of the picks, best first
        for _, j, h in scored:
            if len(chosen) >= p.verify_poses:
                break
            m, rot = jobs[j][0], pools[j][0][h]
            if any(jobs[cj][0] == m and rotation_error_deg(pools[cj][0][ch], rot) < same
                   for cj, ch in chosen):  # fmt: skip
                continue
            chosen.append((j, h))
        refine = opts.refine and p.icp_iterations > 0 and p.verify_icp_iterations > 0

        def check(pick) -> Candidate:  # the short ICP and the exact SCD of one pick
            j, h = pick
            m, _, mapping, pairs = jobs[j]
            rot, trans, count = pools[j][0][h], pools[j][1][h], int(pools[j][2][h])
            cad, scorer = cads[m][0], scorers[m]
            if count < 0:  # a principal-axes pose: its feature inliers, for the report
                src, dst = _paired(cad.xyz, query.xyz, pairs)
                count = int(inlier_mask(src, dst, rot, trans, thr_sq).sum())
            if refine:
                rot, trans = icp_refine(
                    sub, cad.xyz, scorer, rot, trans, p.icp_distance, p.verify_icp_iterations, fit
                )
            scd = scorer.scd(query.xyz, rot, trans)
            return Candidate(mapping, True, rot, trans, scd, len(pairs), count)

        for (j, _), cand in zip(chosen, self.workers.map(check, chosen), strict=True):
            if picks[j] is None or cand.scd < picks[j].scd:
                picks[j] = cand
        return picks, False

    def register(
        self, query: Features, cad: Features, g: int, options: RegisterOptions | None = None
    ) -> RegistrationResult:
        """Pose of one CAD model in the query frame, picked by the lowest SCD d(X, R Y + p)."""
        results, timing_ms = self.register_many(query, [(cad, g)], options)
        return replace(results[0], timing_ms=timing_ms)

    def register_many(
        self,
        query: Features,
        cads: list[tuple[Features, int]],
        options: RegisterOptions | None = None,
    ) -> tuple[list[RegistrationResult], dict[str, float]]:
        """Register the query against several CAD models (each with its G) at once.

        The RANSAC budget is shared: every correspondence set of every model is screened, and
        the full budget goes to the most promising sets overall. Only the model whose pose has
        the lowest SCD gets the ICP polish. Returns one result per model and the stage timings.
        """
        opts = options or RegisterOptions()
        fit = kabsch if opts.up is None else partial(kabsch_about_axis, up=opts.up)
        clock = Stopwatch()
        # Match local features, with and without the symmetry-aided part constraints.
        query_splits = {
            g: partial(self._segment, query, g, np.random.default_rng([opts.seed, g]))
            for g in sorted({g for _, g in cads if self.params.use_symmetry and g >= 2})
        }
        jobs = [
            (m, s, mapping, pairs)
            for m, sets in enumerate(self._match(query, cads, query_splits))
            for s, (mapping, pairs) in enumerate(sets)
        ]  # fmt: skip
        clock.lap("match")
        # RANSAC on every set; score each pose by the single-direction Chamfer distance.
        scorers = [self._scorer(cad) for cad, _ in cads]
        # The query subsample of the coarse scores (screening, verification) and the short ICPs.
        rng = np.random.default_rng([opts.seed, len(query.xyz), 7])
        n_sub = min(self.params.verify_points, len(query.xyz))
        sub = query.xyz[rng.choice(len(query.xyz), n_sub, False)]
        candidates, pools, timed_out = self._solve_all(query, cads, jobs, scorers, opts, fit, sub)
        clock.lap("ransac")
        if self.params.principal_axes and (opts.up is None or self.params.up_yaws > 0):
            pools = self._with_principal_axes(query, cads, jobs, pools, opts.up)
        # Check the runners-up of every set on the geometry too; the lowest SCD still wins.
        picks, late = self._verify(query, cads, jobs, pools, scorers, opts, fit, sub)
        timed_out |= late
        clock.lap("verify")
        p = self.params
        results = [
            _best_of(
                tuple(c for (jm, *_), c in zip(jobs, candidates, strict=True) if jm == m),
                tuple(c for (jm, *_), c in zip(jobs, picks, strict=True) if jm == m and c),
                g, timed_out, p.other_poses, p.ransac.distinct_deg,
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


def _best_of(
    candidates: tuple[Candidate, ...],
    verified: tuple[Candidate, ...],
    g: int,
    timed_out: bool,
    n_others: int = 0,
    distinct_deg: float = 10.0,
) -> RegistrationResult:
    """The lowest-SCD pose among one model's correspondence sets and its verified hypotheses
    (before the final ICP polish), and up to n_others of the next, each farther than
    distinct_deg from the poses before it. `candidates` (one per set) stay the reported
    diagnostics."""
    found = sorted((c for c in candidates + verified if c.found), key=lambda c: c.scd)
    if not found:
        reason = "RANSAC found no consistent 3-point hypothesis"
        return _failed(candidates, g, reason, timed_out, {})
    best, kept = found[0], [found[0]]
    for c in found[1:]:
        if len(kept) > n_others:
            break
        if all(rotation_error_deg(c.rotation, k.rotation) > distinct_deg for k in kept):
            kept.append(c)
    others = tuple(PoseHypothesis(c.rotation, c.translation, c.scd) for c in kept[1:])
    return RegistrationResult(
        True, "", best.rotation, best.translation, best.scd, best.scd,
        best.mapping is not None, g, best.n_correspondences, best.n_inliers, candidates,
        False, timed_out, other_poses=others,
    )  # fmt: skip


def _paired(cad_xyz: np.ndarray, query_xyz: np.ndarray, pairs: np.ndarray):
    """The CAD and query points (P, 3) of the correspondences `pairs` (P, 2) of (query, CAD)
    indices; np.take, a quarter of fancy indexing's time at a table's 6,000 pairs."""
    return np.take(cad_xyz, pairs[:, 1], axis=0), np.take(query_xyz, pairs[:, 0], axis=0)


def _no_pose() -> tuple[np.ndarray, np.ndarray]:
    """The R (3, 3) and p (3,) of an answer without a pose: NaN, so that no caller can use them
    as one by mistake."""
    return np.full((3, 3), np.nan), np.full(3, np.nan)


def _failed(candidates, g, reason, timed_out, timing_ms) -> RegistrationResult:
    rot, trans = _no_pose()
    return RegistrationResult(
        False, reason, rot, trans, np.inf, np.inf, False, g, 0, 0, candidates, False, timed_out,
        timing_ms,
    )  # fmt: skip

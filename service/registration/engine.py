"""The registration engine: symmetry-aided feature matching, RANSAC, geometric verification,
and SCD selection, one module per step (correspondences, screening, verification, results, icp);
the engine holds the parameters, the workers and the per-model caches.

Feature-agnostic: it sees only points and their local features, so FPFH and the learned
encoder plug into the same code.
"""

from dataclasses import replace
from functools import partial

import numpy as np

from service.features.base import Features
from service.geometry.cad_geometry import CadGeometry
from service.geometry.rigid import YawFit, kabsch
from service.model_cache import ModelCache
from service.registration.correspondences import jobs_of, match
from service.registration.icp import polish
from service.registration.params import EngineParams, RegisterOptions
from service.registration.results import RegistrationResult, best_per_model
from service.registration.screening import ransac_every_set
from service.registration.symmetry import Segmentation, segment
from service.registration.verification import coarse_subsample, verify, with_principal_axes
from service.timing import Stopwatch
from service.workers import Workers


class RegistrationEngine:
    def __init__(self, params: EngineParams, threads: int = 1, geometry: CadGeometry | None = None):
        """threads: how many of a request's independent pieces run at once (workers.py); the
        answers are the same for any number. geometry: the models' nearest-point searches and
        distance fields, shared with whoever else reads them (the re-ranking); by default the
        engine's own, on its field_cell and twice the ICP reach (beyond it, a point is simply
        unmatched)."""
        self.params = params
        self.workers = Workers.shared(threads)
        self.geometry = geometry or CadGeometry(params.field_cell, 2.0 * params.icp_distance)
        self._cad_segments = ModelCache()

    def _segment(self, feats: Features, g: int, rng) -> Segmentation:
        p = self.params
        return segment(feats.xyz, feats.local, g, p.symmetry_seeds, p.symmetry_neighbours, rng)

    def _cad_segment(self, cad: Features, g: int) -> Segmentation:
        compute = partial(self._segment, cad, g, np.random.default_rng([g, len(cad.xyz)]))
        return self._cad_segments.get(cad.local, g, compute)

    def _query_splits(self, query: Features, cads, seed: int) -> dict:
        """For each symmetric G among the models, the split of the query into G parts (to run:
        match runs them on the workers), each with its own generator of the request's seed."""
        return {
            g: partial(self._segment, query, g, np.random.default_rng([seed, g]))
            for g in sorted({g for _, g in cads if self.params.use_symmetry and g >= 2})
        }

    def prepare(self, cad: Features, g: int) -> None:
        """Compute what registering against this model derives from it (its split into g parts,
        its KD-tree, distance field and the ICP steps' grid) now, instead of in its first
        request."""
        if self.params.use_symmetry and g >= 2:
            self._cad_segment(cad, g)
        self.geometry.distance_field(cad)
        if self.params.icp_iterations > 0:
            self.geometry.scorer(cad).bounded(self.params.icp_distance)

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
        return match(query, [(cad, g)], splits, self._cad_segment, self.params.k, self.workers)[0]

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
        p, opts = self.params, options or RegisterOptions()
        fit = kabsch if opts.up is None else YawFit(opts.up)  # both compiled (ransac.moments_frame)
        clock = Stopwatch()
        # Match local features, with and without the symmetry-aided part constraints.
        splits = self._query_splits(query, cads, opts.seed)
        jobs = jobs_of(match(query, cads, splits, self._cad_segment, p.k, self.workers))
        clock.lap("match")
        # RANSAC on every set; score each pose by the single-direction Chamfer distance.
        scorers = [self.geometry.scorer(cad) for cad, _ in cads]
        field_of = self.geometry.distance_field
        sub = coarse_subsample(query.xyz, p.verify_points, opts.seed)
        candidates, pools, timed_out = ransac_every_set(
            query, cads, jobs, scorers, sub, opts, fit, p, self.workers, field_of
        )
        clock.lap("ransac")
        # Check the runners-up of every set on the geometry too; the lowest SCD still wins.
        if p.principal_axes and (opts.up is None or p.up_yaws > 0):
            pools = with_principal_axes(query, cads, jobs, pools, opts.up, p)
        picks, late = verify(
            query, cads, jobs, pools, scorers, sub, opts, fit, p, self.workers, field_of
        )
        timed_out |= late
        clock.lap("verify")
        # Each model's pose: the lowest SCD of its sets' and its verified poses.
        results = best_per_model(
            [g for _, g in cads], jobs, candidates, picks, timed_out,
            p.other_poses, p.ransac.distinct_deg,
        )  # fmt: skip
        # Polish the overall best with ICP; keep it only when it lowers the SCD.
        winner = min(range(len(cads)), key=lambda m: results[m].scd)
        if opts.refine and p.icp_iterations > 0 and results[winner].found:
            results[winner] = polish(
                query.xyz, cads[winner][0].xyz, scorers[winner], results[winner],
                p.icp_distance, p.icp_iterations, fit,
            )  # fmt: skip
        clock.lap("refine")
        return results, clock.ms

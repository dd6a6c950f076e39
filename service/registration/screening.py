"""RANSAC on every correspondence set of every model, the budget shared: a screening round of all
sets, then the full budget for the finalists, each pose of theirs scored by the exact SCD."""

import numpy as np

from service.registration.correspondences import Job
from service.registration.params import EngineParams, RegisterOptions
from service.registration.ransac import RansacSearch, run_together
from service.registration.results import Candidate, no_pose
from service.workers import Workers


def ransac_every_set(
    query, cads, jobs: list[Job], scorers, sub, opts: RegisterOptions, fit,
    p: EngineParams, workers: Workers, field_of,
):  # fmt: skip
    """RANSAC on every (model, set) job: a short screening run each, then the full budget
    for the `finalists` jobs whose screening pose fits the query best, whichever model they
    belong to. A finalist's run continues its screening run (RansacSearch), so its
    screening samples count towards the full budget and it can only do better.

    The screening ranks each set's refined pose by the coarse score verification uses (the
    truncated SCD of the query subsample `sub`, looked up in the model's distance field,
    field_of(cad)): most sets are screened out, and their exact SCDs (scorers[m]) took about
    10% of a table's RANSAC. (Ranking the unrefined poses saved as much again, but lost 1-2
    table cases per cell of `corsair eval`.) Only the finalists, and for a model with none of
    them its best screened set, get the exact SCD; the others are reported as screened out,
    and their hypotheses still go to verification. Returns each job's candidate, its kept
    hypotheses (None when it found none) and whether the deadline cut RANSAC short."""
    budget = p.ransac.max_iterations

    def start(job) -> RansacSearch | None:
        m, s, _, pairs = job
        if len(pairs) < 3:
            return None
        rng = np.random.default_rng([opts.seed, m, 1 + s])
        return RansacSearch.of_pairs(cads[m][0].xyz, query.xyz, pairs, p.ransac, rng, fit)

    searches = workers.map(start, jobs)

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
        field = field_of(cads[jobs[i][0]][0])
        return float(field.mean_distance(sub, rot[None], trans[None])[0])

    everyone, live = range(len(jobs)), [s for s in searches if s is not None]
    if len(jobs) <= p.finalists or p.screen_iterations >= budget:
        run_grouped(live, budget, opts.deadline, workers)
        results = workers.map(finish, everyone)
    else:
        run_grouped(live, p.screen_iterations, opts.deadline, workers)
        coarse = workers.map(screen, everyone)
        finalists = sorted(everyone, key=lambda i: coarse[i])[: p.finalists]
        going_on = [run for i in finalists if (run := searches[i]) is not None]
        run_grouped(going_on, budget, opts.deadline, workers)
        scored = set(finalists)
        for m in {jm for jm, *_ in jobs} - {jobs[i][0] for i in finalists}:
            scored.add(min((i for i in everyone if jobs[i][0] == m), key=lambda i: coarse[i]))
        results = workers.map(
            lambda i: finish(i) if i in scored else screened_out(jobs[i], searches[i]),
            everyone,
        )
    pools = [s.hypotheses() if s is not None and s.found else None for s in searches]
    timed_out = any(s.timed_out for s in live)
    return results, pools, timed_out


def run_grouped(searches: list[RansacSearch], budget: int, deadline, workers: Workers) -> None:
    """run_together on the workers: the searches in one group per thread, the groups about
    equal in correspondences (what a batch's work scales with). A search's samples and
    poses are the same in any group (run_together's), so the grouping changes no answer."""
    sizes, group_of = [0] * workers.threads, {}
    for i in sorted(range(len(searches)), key=lambda i: -searches[i].m):  # largest first
        group_of[i] = sizes.index(min(sizes))
        sizes[group_of[i]] += searches[i].m
    groups = [[s for i, s in enumerate(searches) if group_of[i] == g] for g in range(len(sizes))]
    workers.map(lambda group: run_together(group, budget, deadline), [g for g in groups if g])


def screened_out(job: Job, search: RansacSearch | None) -> Candidate:
    """A set that did not reach the final round: its inliers, no pose or exact SCD."""
    _, _, mapping, pairs = job
    n_inliers = 0 if search is None else search.best_inliers
    rot, trans = no_pose()
    return Candidate(mapping, False, rot, trans, np.inf, len(pairs), n_inliers, screened_out=True)

"""What a registration answers: the outcome of each correspondence set, the pose picked for each
model (the lowest SCD) and its runners-up."""

from dataclasses import dataclass, field

import numpy as np

from service.geometry.rigid import rotation_error_deg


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
    scale: float = 1.0  # as RegistrationResult.scale


@dataclass(frozen=True)
class RegistrationResult:
    """``query ≈ scale * rotation @ cad + translation``; `found` is False when no set gave a
    pose."""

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
    # s of ``query ≈ s * rotation @ cad + translation``: 1 for a rigid registration (the
    # default, "scale": "fixed"); with "estimate", the model's size in the query.
    scale: float = 1.0

    @property
    def inlier_ratio(self) -> float:
        return self.n_inliers / max(self.n_correspondences, 1)


def best_of(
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


def no_pose() -> tuple[np.ndarray, np.ndarray]:
    """The R (3, 3) and p (3,) of an answer without a pose: NaN, so that no caller can use them
    as one by mistake."""
    return np.full((3, 3), np.nan), np.full(3, np.nan)


def _failed(candidates, g, reason, timed_out, timing_ms) -> RegistrationResult:
    rot, trans = no_pose()
    return RegistrationResult(
        False, reason, rot, trans, np.inf, np.inf, False, g, 0, 0, candidates, False, timed_out,
        timing_ms,
    )  # fmt: skip


def best_per_model(
    gs: list[int],
    jobs: list,
    candidates: list[Candidate],
    picks: list[Candidate | None],
    timed_out: bool,
    n_others: int,
    distinct_deg: float,
) -> list[RegistrationResult]:
    """best_of for each model m (its G: gs[m]) of the sets `jobs` (m, set, mapping, pairs):
    among its sets' candidates and its verified picks (one entry per job each; a pick None:
    none was)."""
    return [
        best_of(
            tuple(c for (jm, *_), c in zip(jobs, candidates, strict=True) if jm == m),
            tuple(c for (jm, *_), c in zip(jobs, picks, strict=True) if jm == m and c),
            g, timed_out, n_others, distinct_deg,
        )
        for m, g in enumerate(gs)
    ]  # fmt: skip

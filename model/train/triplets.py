"""(Y, P, N) training triplets: an anchor shape, a P from P_G(Y), an N from N_G(Y), each
augmented and voxelised, with the local point pairs between their voxels.

Every draw is a pure function of (seed, step, k), so a resumed run sees the same data as an
uninterrupted one, whatever happened before the checkpoint.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from model.train import pairs
from model.train.batch import ViewVoxels, voxelise_view
from model.train.config import AugmentConfig, LossConfig, PairsConfig
from model.train.data import TrainShape, augment


@dataclass(frozen=True)
class Hardest:
    """Hardest-negative candidates for anchors (rows of one view) among rows of others."""

    anchors: np.ndarray  # (A,) rows of the anchor view
    candidates: tuple[np.ndarray, ...]  # rows of each candidate view, in view order
    allowed: np.ndarray  # (A, sum of candidate counts) bool: far enough in NCC to be negative


@dataclass(frozen=True)
class Triplet:
    """Voxels of Y, P, N; pairs index their rows: positives (Y, P), negatives (Y, P), (Y, N)."""

    views: tuple[ViewVoxels, ViewVoxels, ViewVoxels]
    shapes: tuple[int, int, int]
    positives: np.ndarray
    negatives_p: np.ndarray
    negatives_n: np.ndarray
    matched: float  # fraction of Y's voxels with a positive in P
    hardest_y: Hardest | None  # anchors in Y, candidates in P and N
    hardest_p: Hardest | None  # anchors in P, candidates in Y


class TripletSampler:
    """Draws the triplets of a step from shapes, their global sets and the augmentation."""

    def __init__(
        self,
        shapes: list[TrainShape],
        sets: pairs.GlobalSets,
        *,
        real_weight: float,
        points: int,
        voxel_size: float,
        augment_params: AugmentConfig,
        pair_params: PairsConfig,
        loss_params: LossConfig,
        seed: int,
        input_features: str = "ones",
    ):
        anchors = sets.anchors
        if len(anchors) == 0:
            raise ValueError("no shape has both a positive and a negative: loosen delta+/-")
        real = np.array([shapes[i].source == "real" for i in anchors], bool)
        self.real_anchors, self.gen_anchors = anchors[real], anchors[~real]
        self.shapes, self.sets = shapes, sets
        self.real_weight = real_weight if len(self.real_anchors) and len(self.gen_anchors) else 0
        self.points, self.voxel = points, voxel_size
        self.aug, self.pp, self.lp = augment_params, pair_params, loss_params
        self.seed, self.input_features = seed, input_features

    def step(self, step: int, batch: int) -> list[Triplet]:
        return [self.triplet(np.random.default_rng([self.seed, step, k])) for k in range(batch)]

    def _view(self, index: int, rng: np.random.Generator) -> ViewVoxels:
        ncc = self.shapes[index].sample(self.points, rng)
        return voxelise_view(augment(ncc, index, rng, self.aug), self.voxel, self.input_features)

    def _anchor(self, rng: np.random.Generator) -> int:
        use_real = len(self.gen_anchors) == 0 or rng.random() < self.real_weight
        return int(rng.choice(self.real_anchors if use_real else self.gen_anchors))

    def triplet(self, rng: np.random.Generator) -> Triplet:
        # Y from the anchors, N from N_G(Y), P from P_G(Y): redrawn until enough of Y matches.
        y_index = self._anchor(rng)
        n_index = int(rng.choice(self.sets.negatives[y_index]))
        y, n = self._view(y_index, rng), self._view(n_index, rng)
        radius = self.pp.positive_radius * self.voxel
        best = None
        for _ in range(self.pp.draws):
            p_index = int(rng.choice(self.sets.positives[y_index]))
            if self.pp.self_positive and rng.random() < self.pp.self_positive:
                p_index = y_index  # another sample and pose of the same shape
            p = self._view(p_index, rng)
            matched = pairs.matched_fraction(y.ncc, p.ncc, radius)
            if best is None or matched > best[2]:
                best = (p_index, p, matched)
            if matched >= self.pp.min_matched:
                break
        assert best is not None  # the loop ran at least once
        p_index, p, matched = best
        return self._pairs((y, p, n), (y_index, p_index, n_index), matched, rng)

    def _pairs(self, views, shapes, matched, rng) -> Triplet:
        y, p, n = views
        sym_y, sym_p = (
            (self.shapes[shapes[0]].symmetries, self.shapes[shapes[1]].symmetries)
            if self.pp.symmetric_negatives
            else ((), ())
        )
        radius, far = self.pp.positive_radius * self.voxel, self.pp.negative_radius * self.voxel
        pos = pairs.positive_pairs(y.ncc, p.ncc, radius, self.pp.max_positive_pairs, rng)
        count = max(len(pos), 64)
        neg_p = pairs.negative_pairs(y.ncc, p.ncc, count, far, rng, sym_y)
        neg_n = pairs.negative_pairs(y.ncc, n.ncc, count, far, rng, sym_y)
        hy = hp = None
        if self.lp.hardest_negative and len(pos):
            hy = self._hardest(y, np.unique(pos[:, 0]), (p, n), far, sym_y, rng)
            hp = self._hardest(p, np.unique(pos[:, 1]), (y,), far, sym_p, rng)
        return Triplet(views, shapes, pos, neg_p, neg_n, matched, hy, hp)

    def _hardest(self, anchor_view, anchors, others, far, symmetries, rng) -> Hardest:
        k = self.lp.hardest_candidates
        cands = tuple(rng.permutation(len(v.ncc))[:k] for v in others)
        cand_ncc = np.concatenate([v.ncc[c] for v, c in zip(others, cands, strict=True)])
        allowed = pairs.far_mask(anchor_view.ncc[anchors], cand_ncc, far, symmetries)
        return Hardest(anchors, cands, allowed)

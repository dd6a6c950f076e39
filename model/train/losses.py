"""The losses of Sec. IV-A/B on unit-length features.

Contrastive (Eq. 4): positives pulled within p+ = 0.1, negatives pushed beyond p- = 1.5,
squared hinges. Each term is a MEAN over its pairs (FCGF's choice) rather than the paper's
sum, so the weight of a term does not change with the number of pairs. Hardest-negative
mining (FCGF's HardestContrastiveLoss): each positive pair's points take, as their negative,
the nearest feature among sampled candidate voxels far enough in NCC. Triplet (Eq. 8) on the
global features, margin 1.
"""

from __future__ import annotations

import torch

from model.train.config import LossConfig
from model.train.triplets import Hardest, Triplet


def distance(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Row-wise L2 distances of a, b (K, C); the clamp keeps the gradient finite at 0."""
    return ((a - b) ** 2).sum(-1).clamp_min(1e-12).sqrt()


def contrastive_terms(
    f_a: torch.Tensor,
    f_b: torch.Tensor,
    pos: torch.Tensor,
    neg: torch.Tensor,
    p_pos: float = 0.1,
    p_neg: float = 1.5,
) -> tuple[torch.Tensor, torch.Tensor]:
    """(positive, negative) means of Eq. 4 for pairs pos (K, 2), neg (L, 2) of rows of f_a, f_b."""
    zero = f_a.new_zeros(())
    d_pos = distance(f_a[pos[:, 0]], f_b[pos[:, 1]]) if len(pos) else None
    d_neg = distance(f_a[neg[:, 0]], f_b[neg[:, 1]]) if len(neg) else None
    pos_loss = zero if d_pos is None else (d_pos - p_pos).clamp_min(0).pow(2).mean()
    neg_loss = zero if d_neg is None else (p_neg - d_neg).clamp_min(0).pow(2).mean()
    return pos_loss, neg_loss


def hardest_negative(
    anchors: torch.Tensor, candidates: torch.Tensor, allowed: torch.Tensor, p_neg: float = 1.5
) -> torch.Tensor:
    """Mean of max(0, p- - d_hardest)^2, d_hardest the nearest allowed candidate in feature
    space of each anchor row (A, C) among candidates (K, C); allowed (A, K) bool."""
    sq = (anchors**2).sum(1, keepdim=True) + (candidates**2).sum(1) - 2 * anchors @ candidates.T
    dist = sq.clamp_min(1e-12).sqrt().masked_fill(~allowed, float("inf"))
    hardest, _ = dist.min(dim=1)
    keep = torch.isfinite(hardest)
    if not keep.any():
        return anchors.new_zeros(())
    return (p_neg - hardest[keep]).clamp_min(0).pow(2).mean()


def triplet_loss(
    g_y: torch.Tensor, g_p: torch.Tensor, g_n: torch.Tensor, margin: float = 1.0
) -> torch.Tensor:
    """Mean of max(margin + |g_y - g_p| - |g_y - g_n|, 0) over the rows (Eq. 8)."""
    return (margin + distance(g_y, g_p) - distance(g_y, g_n)).clamp_min(0).mean()


def _hardest_term(anchor_f, others_f, h: Hardest, p_neg: float) -> torch.Tensor:
    cands = torch.cat([f[torch.from_numpy(c)] for f, c in zip(others_f, h.candidates, strict=True)])
    return hardest_negative(
        anchor_f[torch.from_numpy(h.anchors)], cands, torch.from_numpy(h.allowed), p_neg
    )


def local_loss(
    f_y: torch.Tensor, f_p: torch.Tensor, f_n: torch.Tensor, t: Triplet, cfg: LossConfig
) -> tuple[torch.Tensor, torch.Tensor]:
    """(positive, negative) local terms of one triplet from its views' features (rows = voxels).

    Negatives: with hardest_negative, the mean of the hardest terms of Y's anchors (against P
    and N) and of P's anchors (against Y); otherwise Eq. 4 on the random (Y, P) and (Y, N) pairs.
    """
    pos = torch.from_numpy(t.positives)
    pos_loss, neg_p = contrastive_terms(
        f_y, f_p, pos, torch.from_numpy(t.negatives_p), cfg.p_pos, cfg.p_neg
    )
    if t.hardest_y is not None and t.hardest_p is not None:
        hy = _hardest_term(f_y, (f_p, f_n), t.hardest_y, cfg.p_neg)
        hp = _hardest_term(f_p, (f_y,), t.hardest_p, cfg.p_neg)
        return pos_loss, (hy + hp) / 2
    _, neg_n = contrastive_terms(
        f_y, f_n, pos[:0], torch.from_numpy(t.negatives_n), cfg.p_pos, cfg.p_neg
    )
    return pos_loss, (neg_p + neg_n) / 2

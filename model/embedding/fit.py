"""Training the descriptor head on the whole Chamfer matrix of the database (listwise).

Each step draws anchor views (full or partial, random pose) of random database shapes and one
full view of every database shape (the "catalog side"). The head's embeddings give logits
-||e_anchor - e_model||^2 over the models; the target puts `self_mass` on the anchor's own shape
(a partial view must land near its full shape) and the rest on the others by their Chamfer
distance to it, softmax(-(d_ij - d_i,min) / tau_i), tau_i = tau_scale x (the M-th nearest minus
the nearest), so the M nearest carry most of it. The loss is the cross-entropy between the two.
Every shape pair of the database (1,225 for 50 shapes), under every view, supervises.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F

from model.embedding.head import DescriptorHead, HeadConfig
from model.embedding.views import ViewFeatures
from service.features.classical import SHAPE_DIM


@dataclass(frozen=True)
class FitConfig:
    steps: int = 1500
    anchors: int = 128
    lr: float = 1e-3
    weight_decay: float = 1e-4
    self_mass: float = 0.3
    tau_scale: float = 0.5
    m: int = 5
    canonical_prob: float = 0.5  # a step's catalog side is the whole unmoved shape this often
    seed: int = 0


def targets(cd: np.ndarray, self_mass: float, tau_scale: float, m: int) -> np.ndarray:
    """(S, S) rows summing to 1: self_mass on the diagonal, the rest by Chamfer distance."""
    s = len(cd)
    out = np.zeros((s, s))
    for i in range(s):
        others = np.delete(np.arange(s), i)
        d = np.sort(cd[i, others])
        tau = max(tau_scale * (d[min(m, len(d)) - 1] - d[0]), 1e-6)
        w = np.exp(-(cd[i, others] - d[0]) / tau)
        out[i, others] = (1 - self_mass) * w / w.sum()
        out[i, i] = self_mass
    return out


def sq_distances(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    return (a[:, None, :] - b[None, :, :]).pow(2).sum(-1)


def fit(
    views: ViewFeatures, cd: np.ndarray, head_config: HeadConfig | None = None,
    config: FitConfig | None = None, shape_dim: int = SHAPE_DIM,
) -> tuple[DescriptorHead, list[float]]:  # fmt: skip
    """A head trained on views (shapes, V, dim) of the shapes whose Chamfer matrix is cd; the
    last shape_dim columns are the hand-made distributions (the head's linear base)."""
    config = config or FitConfig()
    feats = views.features
    s, v, dim = feats.shape
    head_config = head_config or HeadConfig(in_dim=dim, shape_start=dim - shape_dim)
    flat = feats.reshape(-1, dim)
    torch.manual_seed(config.seed)  # before the head: its initial weights come from it
    head = DescriptorHead(head_config, flat.mean(0), flat.std(0) + 1e-3)
    rng = np.random.default_rng(config.seed)
    target = torch.as_tensor(
        targets(cd, config.self_mass, config.tau_scale, config.m), dtype=torch.float32
    )
    x = torch.as_tensor(feats)
    opt = torch.optim.AdamW(head.parameters(), lr=config.lr, weight_decay=config.weight_decay)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, config.steps)
    history = []
    for _ in range(config.steps):
        shape = rng.integers(0, s, config.anchors)
        anchor = x[shape, rng.integers(1, v, config.anchors)]
        if rng.random() < config.canonical_prob:
            catalog = x[:, 0]
        else:
            catalog = x[np.arange(s), rng.integers(1, 1 + views.full, s)]
        head.train()
        logits = -sq_distances(head(anchor), head(catalog))
        loss = -(target[shape] * F.log_softmax(logits, dim=1)).sum(1).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
        sched.step()
        history.append(loss.item())
    return head.eval(), history

"""The head's input: a frozen shipped encoder's coarse levels pooled, and the shape distribution.

One cloud in its category's canonical units (xyz / the catalog's scale, as the service encodes a
query) -> voxels at the encoder's voxel size -> the encoder's outputs at s4 and s8 (torch, eval
mode, no gradient) -> their per-channel mean and max over the voxels, concatenated with the
served shape distribution of the voxel means (service/features/classical.py) and, with
`fine_d2`, a finer D2 histogram of them (FINE_D2_BINS bins on [0, FINE_D2_MAX] canonical units).
The encoder is never trained here, so these vectors are computed once per view and cached
(views.py).
"""

from __future__ import annotations

import copy
from pathlib import Path

import numpy as np
import torch

from model.encoder.checkpoint import load_checkpoint
from service.features.classical import SHAPE_DIM, shape_distribution
from service.features.invariants import input_features
from service.features.kernel_maps import build_kernel_maps, voxelise

CHECKPOINTS = Path(__file__).resolve().parents[1] / "checkpoints"
SHIPPED = {"chair": "chair-local-10500.pt", "table": "table-local-5750.pt"}
FINE_D2_BINS, FINE_D2_MAX, FINE_D2_PAIRS = 64, 1.5, 20_000


def fine_d2(xyz: np.ndarray) -> np.ndarray:
    """(FINE_D2_BINS,) float32 summing to 1: distances of FINE_D2_PAIRS random point pairs
    (fixed seed), longer ones than FINE_D2_MAX in the last bin."""
    rng = np.random.default_rng(0)
    i, j = rng.integers(0, len(xyz), size=(2, FINE_D2_PAIRS))
    dist = np.linalg.norm(xyz[i] - xyz[j], axis=1)
    b = np.minimum((dist * (FINE_D2_BINS / FINE_D2_MAX)).astype(np.int64), FINE_D2_BINS - 1)
    return (np.bincount(b, minlength=FINE_D2_BINS) / FINE_D2_PAIRS).astype(np.float32)


class FrozenEncoder:
    """features(xyz) -> (dim,) float32: [mean s8, max s8, mean s4, max s4, shape distribution,
    (fine D2)]; the hand-made part, shape_dim columns, comes last."""

    def __init__(self, checkpoint: str | Path, fine_d2: bool = False):
        self.model, self.config, _ = load_checkpoint(checkpoint)
        self.model.requires_grad_(False)
        self.fine_d2 = fine_d2
        c = self.model.CHANNELS
        self.shape_dim = SHAPE_DIM + (FINE_D2_BINS if fine_d2 else 0)
        self.dim = 2 * (c[3] + c[2]) + self.shape_dim
        self.shape_slice = slice(self.dim - self.shape_dim, self.dim)  # the hand-made part
        self.served_slice = slice(self.dim - self.shape_dim, self.dim - self.shape_dim + SHAPE_DIM)
        self.version = "pool-s8-s4+sd" + ("+d2-64" if fine_d2 else "")
        self.hand_only = False

    @classmethod
    def shipped(cls, category: str, fine_d2: bool = False) -> FrozenEncoder:
        return cls(CHECKPOINTS / SHIPPED[category], fine_d2)

    def features(self, xyz: np.ndarray) -> np.ndarray:
        """xyz (N, 3) in canonical units -> (dim,) float32."""
        voxels = voxelise(np.asarray(xyz, np.float32), self.config.voxel_size)
        if self.hand_only:
            return np.concatenate(self._shape(voxels.means)).astype(np.float32)
        feats = input_features(self.config.input_features, voxels.means, self.config.voxel_size)
        maps = build_kernel_maps(voxels.coords).maps
        with torch.no_grad():
            tensors = {k: torch.from_numpy(v) for k, v in maps.items()}
            _, _, out_s4, out_s8 = self.model.encode(torch.from_numpy(feats), tensors)
        pooled = [t.numpy() for h in (out_s8, out_s4) for t in (h.mean(0), h.amax(0))]
        return np.concatenate([*pooled, *self._shape(voxels.means)]).astype(np.float32)

    def _shape(self, means: np.ndarray) -> list[np.ndarray]:
        return [shape_distribution(means)] + ([fine_d2(means)] if self.fine_d2 else [])

    def hand_made(self) -> FrozenEncoder:
        """The same inputs without the encoder's columns (an ablation: the head on the
        hand-made distributions alone); features then skip the network."""
        out = copy.copy(self)
        out.hand_only, out.dim = True, self.shape_dim
        out.shape_slice = slice(0, self.shape_dim)
        out.served_slice = slice(0, SHAPE_DIM)
        out.version = self.version.replace("pool-s8-s4+", "")
        return out

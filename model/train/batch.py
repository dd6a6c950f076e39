"""Views -> voxels -> one batched network input, exactly as the service voxelises a query.

Each view is voxelised on its own (service/features/kernel_maps.py, the same call as
LearnedExtractor) and the voxels of all views are concatenated in view order with a batch
index: each view's voxels are sorted by (x, y, z), so the concatenation is in sorted
(batch, x, y, z) order and row `offsets[c] + i` of the batch is voxel i of view c. A voxel's
NCC is the mean of its points' clean NCC (the pose is rigid, so this is the voxel mean mapped
back to NCC, without the noise).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from model.train.data import View
from service.features.invariants import input_features
from service.features.kernel_maps import build_kernel_maps, voxelise


@dataclass(frozen=True)
class ViewVoxels:
    """coords (M, 3) int64 voxel coordinates; xyz (M, 3) voxel means (posed); ncc (M, 3);
    feats (M, C) the network's input features (service/features/invariants.py)."""

    coords: np.ndarray
    xyz: np.ndarray
    ncc: np.ndarray
    feats: np.ndarray


def voxelise_view(view: View, voxel_size: float, input_kind: str = "ones") -> ViewVoxels:
    voxels = voxelise(view.xyz, voxel_size)
    counts = np.bincount(voxels.inverse)[:, None]
    ncc = np.stack([np.bincount(voxels.inverse, weights=view.ncc[:, d]) for d in range(3)], 1)
    feats = input_features(input_kind, voxels.means, voxel_size)
    return ViewVoxels(voxels.coords, voxels.means, (ncc / counts).astype(np.float32), feats)


@dataclass(frozen=True)
class Batch:
    """The network's input for C views: feats (N, C_in), maps by name, batch_s8 (N_s8,)."""

    feats: torch.Tensor
    maps: dict[str, torch.Tensor]
    batch_s8: torch.Tensor
    num_clouds: int
    offsets: np.ndarray  # (C + 1,): view c's voxels are rows offsets[c]:offsets[c + 1]

    def rows(self, cloud: int) -> slice:
        return slice(int(self.offsets[cloud]), int(self.offsets[cloud + 1]))


def collate(views: list[ViewVoxels]) -> Batch:
    coords = np.concatenate([v.coords for v in views])
    batch = np.concatenate([np.full(len(v.coords), c, np.int64) for c, v in enumerate(views)])
    maps = build_kernel_maps(coords, batch)
    offsets = np.cumsum([0] + [len(v.coords) for v in views])
    return Batch(
        feats=torch.from_numpy(np.concatenate([v.feats for v in views])),
        maps={name: torch.from_numpy(m) for name, m in maps.maps.items()},
        batch_s8=torch.from_numpy(maps.batch[3]),
        num_clouds=len(views),
        offsets=offsets,
    )

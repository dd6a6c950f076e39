"""Voxels and kernel maps for the sparse ResUNet, in numpy, outside the network graph.

A kernel map (N_out, 27) int64 says, for output voxel i and kernel offset k (`OFFSETS[k]`), which
row of the input features is its neighbour there; a missing neighbour is N_in, the index of the
zero row the sparse convolution appends to its input. Maps per ResUNet level (s1, s2, s4, s8):

    sub_sL        submanifold 3x3x3 conv at level L: output voxels = input voxels
    down_sL_s2L   stride-2 conv: output Q gathers the level-L voxels 2Q + OFFSETS
    up_s2L_sL     transposed conv (the down map inverted): output p gathers the coarse voxel Q
                  with p = 2Q + OFFSETS[k]; output voxels = the encoder's level-L voxels

These are MinkowskiEngine's semantics for kernel 3, stride 2, and those of dense conv3d and
conv_transpose3d with padding 1 (output_padding 1) on a grid.

Invariant: the voxels of every level are in sorted-key order, i.e. sorted by (batch, x, y, z)
integer coordinates, and row i of any feature tensor at that level belongs to voxel i. In
particular row i of the local features belongs to `Voxels.coords[i]` and `Voxels.means[i]`, and
the order does not depend on the order of the input points.

Hashing: a voxel's key is one int64 (batch, x, y, z in a mixed radix with a margin of 2 voxels on
every side, so neighbour keys never wrap); a lookup walks the sorted keys once per kernel offset
(`neighbour_rows`, compiled).
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass

import numpy as np

from service.jit import compiled

# The 27 offsets of a 3x3x3 kernel, x slowest and z fastest: the order of a dense
# (C_out, C_in, 3, 3, 3) weight indexed [x, y, z] flattened, which the tests rely on.
OFFSETS = np.array(list(itertools.product((-1, 0, 1), repeat=3)), dtype=np.int64)
LEVELS = 4  # s1, s2, s4, s8: FCGF's three stride-2 levels
STRIDES = tuple(2**level for level in range(LEVELS))
MAP_NAMES = (
    *(f"sub_s{s}" for s in STRIDES),
    *(f"down_s{s}_s{2 * s}" for s in STRIDES[:-1]),
    *(f"up_s{2 * s}_s{s}" for s in reversed(STRIDES[:-1])),
)
_MARGIN = 2  # 2Q - 1 can lie two voxels below the smallest child coordinate
_MAX_KEYS = 2**62


class GridTooLarge(ValueError):
    """The cloud spans too many voxels for one int64 key per voxel."""


class _Grid:
    """A mixed radix for the (batch, x, y, z) integer coordinates of one level."""

    def __init__(self, coords: np.ndarray, batch: np.ndarray):
        self.origin = coords.min(axis=0) - _MARGIN
        self.extent = coords.max(axis=0) - self.origin + _MARGIN + 1
        # In floats: the int64 product would wrap around for exactly the clouds it must refuse.
        volume = float(np.prod(self.extent.astype(np.float64))) * (float(batch.max()) + 1.0)
        if volume >= _MAX_KEYS:
            spans = (self.extent - 2 * _MARGIN - 1).tolist()
            raise GridTooLarge(f"the points span {spans} voxels along x, y, z: too many to hash")
        ex, ey, ez = (int(e) for e in self.extent)
        self.strides = np.array([ey * ez, ez, 1], dtype=np.int64)
        self.batch_stride = np.int64(ex * ey * ez)
        self.offset_keys = OFFSETS @ self.strides  # (27,): key(c + d) = key(c) + offset_keys[d]

    def encode(self, batch: np.ndarray, coords: np.ndarray) -> np.ndarray:
        return batch * self.batch_stride + (coords - self.origin) @ self.strides

    def decode(self, keys: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        batch, rest = np.divmod(keys, self.batch_stride)
        coords = np.empty((len(keys), 3), dtype=np.int64)
        for axis in range(3):
            coords[:, axis], rest = np.divmod(rest, self.strides[axis])
        return batch, coords + self.origin


@compiled("i8[:, ::1](i8[::1], i8[::1], i8[::1])")
def neighbour_rows(keys, base, offset_keys):
    """(Q, D): the row in the sorted `keys` of the key base[q] + offset_keys[d], or len(keys)
    where no voxel has it. base must be sorted too: then each offset's queries are sorted, and
    one forward walk through `keys` answers them all (a merge, not a search per query)."""
    n, q, d = keys.shape[0], base.shape[0], offset_keys.shape[0]
    rows = np.empty((q, d), np.int64)
    for j in range(d):
        at = 0
        for i in range(q):
            want = base[i] + offset_keys[j]
            while at < n and keys[at] < want:
                at += 1
            rows[i, j] = at if at < n and keys[at] == want else n
    return rows


@dataclass(frozen=True)
class Voxels:
    """The occupied voxels of a cloud (or of a batch of clouds), in sorted-key order.

    coords (M, 3) int64: floor(xyz / voxel_size); batch (M,) int64: cloud index;
    means (M, 3) float32: mean of each voxel's points, input units;
    inverse (N,) int64: the voxel of each input point.
    """

    coords: np.ndarray
    batch: np.ndarray
    means: np.ndarray
    inverse: np.ndarray


def voxelise(xyz: np.ndarray, voxel_size: float, batch: np.ndarray | None = None) -> Voxels:
    """Quantise xyz (N, 3) at voxel_size; batch (N,) int64 cloud indices (default: all 0)."""
    if not voxel_size > 0:
        raise ValueError(f"voxel_size must be > 0; got {voxel_size}")
    pts = np.asarray(xyz, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 3 or len(pts) == 0:
        raise ValueError(f"xyz must be a non-empty (N, 3) array; got shape {pts.shape}")
    if not np.isfinite(pts).all():
        raise ValueError("xyz contains NaN or infinite values")
    batch = np.zeros(len(pts), np.int64) if batch is None else np.asarray(batch, np.int64)
    coords = np.floor(pts / voxel_size).astype(np.int64)
    grid = _Grid(coords, batch)
    keys, inverse = np.unique(grid.encode(batch, coords), return_inverse=True)
    inverse = inverse.reshape(-1)
    counts = np.bincount(inverse)
    sums = np.stack([np.bincount(inverse, weights=pts[:, d]) for d in range(3)], axis=1)
    batch_v, coords_v = grid.decode(keys)
    return Voxels(coords_v, batch_v, (sums / counts[:, None]).astype(np.float32), inverse)


@dataclass(frozen=True)
class KernelMaps:
    """Voxels of every level and the maps between them (see the module docstring).

    coords[l] (N_l, 3) int64 and batch[l] (N_l,) int64: level l's voxels (stride 2**l), in
    sorted-key order, coordinates in level-l units; maps[name] (N_out, 27) int64, name in MAP_NAMES.
    """

    coords: tuple[np.ndarray, ...]
    batch: tuple[np.ndarray, ...]
    maps: dict[str, np.ndarray]

    @property
    def sizes(self) -> tuple[int, ...]:
        return tuple(len(c) for c in self.coords)


def build_kernel_maps(coords: np.ndarray, batch: np.ndarray | None = None) -> KernelMaps:
    """All LEVELS levels and maps for the voxels `coords` (M, 3) int64 of `voxelise`.

    coords must be unique and in sorted-key order (as `voxelise` returns them); batch (M,) is
    their cloud index (default: one cloud). Neighbours never cross clouds.
    """
    coords = np.asarray(coords, dtype=np.int64)
    batch = np.zeros(len(coords), np.int64) if batch is None else np.asarray(batch, np.int64)
    grid = _Grid(coords, batch)
    keys = grid.encode(batch, coords)
    if len(keys) == 0 or np.any(np.diff(keys) <= 0):
        raise ValueError("coords must be non-empty unique voxels in sorted order (use voxelise)")
    levels = [(coords, batch, grid, keys)]
    for _ in range(LEVELS - 1):
        fine_coords, fine_batch, *_ = levels[-1]
        levels.append(_coarsen(fine_coords // 2, fine_batch))
    maps = {}
    for (_, _, g, k), stride in zip(levels, STRIDES, strict=True):
        maps[f"sub_s{stride}"] = neighbour_rows(k, k, g.offset_keys)
    for (_, _, g, k), (c2, b2, *_), stride in zip(
        levels[:-1], levels[1:], STRIDES[:-1], strict=True
    ):
        down = neighbour_rows(k, g.encode(b2, 2 * c2), g.offset_keys)
        maps[f"down_s{stride}_s{2 * stride}"] = down
        maps[f"up_s{2 * stride}_s{stride}"] = _transpose(down, len(k))
    ordered = {name: maps[name] for name in MAP_NAMES}
    return KernelMaps(tuple(lv[0] for lv in levels), tuple(lv[1] for lv in levels), ordered)


def _coarsen(coords: np.ndarray, batch: np.ndarray):
    """The unique voxels among (possibly repeated) coords, sorted, with their grid and keys."""
    grid = _Grid(coords, batch)
    keys = np.unique(grid.encode(batch, coords))
    batch_c, coords_c = grid.decode(keys)
    return coords_c, batch_c, grid, keys


@compiled("i8[:, ::1](i8[:, ::1], i8)")
def _transpose(down, n_fine):
    """The transposed-conv map fine <- coarse from the strided map coarse <- fine.

    down[Q, k] = p means fine voxel p = 2Q + OFFSETS[k]; then up[p, k] = Q. Each (p, k) has at
    most one Q, because Q = (p - OFFSETS[k]) / 2.
    """
    n_coarse, d = down.shape
    up = np.full((n_fine, d), n_coarse, np.int64)
    for q in range(n_coarse):
        for k in range(d):
            p = down[q, k]
            if p != n_fine:
                up[p, k] = q
    return up

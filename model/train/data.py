"""Training shapes and their augmented views.

Every shape is kept in normalised canonical coordinates (NCC): canonical pose, bounding box
centred at the origin, bounding-box diagonal 1. Real ShapeNet PC15k shapes are centred and
scaled so; generated ones (model/shapes) already are. The real shapes of a category are split
by sorted file name: the last `val_count` are the held-out validation shapes (as in
service/eval: the last shapes are the queries), which training never samples.

A view is one augmented cloud: points drawn from the shape, thinned (density), possibly cut to
what one viewpoint sees (hidden-point removal), noised, then rigidly moved:
xyz = R @ (ncc + noise) + p. The clean ncc of every point is kept for pair mining.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from model.shapes import Shape, Symmetry, generate
from model.shapes.shape import X_MIRROR, Z_MIRROR
from model.train.config import AugmentConfig
from service.catalog import model_files
from service.geometry.rigid import random_rotation, rotation_about

VIEW_TRIES = 10
# Real shapes have no symmetry metadata: assumed per category, as service/eval assumes them.
ASSUMED_SYMMETRY = {
    "chair": Symmetry((X_MIRROR,), 1),
    "table": Symmetry((X_MIRROR, Z_MIRROR), 2),
}
CONTINUOUS_STEPS = 12  # rotations standing for a continuous symmetry about the up axis


def symmetry_maps(symmetry: Symmetry) -> tuple[np.ndarray, ...]:
    """The 3x3 maps S != I of NCC with S(shape) = shape: rotations about +y, mirrors, and
    their products. A point and its images are equally good matches: never negatives."""
    order = CONTINUOUS_STEPS if symmetry.rotation_order == 0 else symmetry.rotation_order
    up = np.array([0.0, 1.0, 0.0])
    rotations = [rotation_about(up, 2 * np.pi * k / order) for k in range(order)]
    mirrors = [np.eye(3) - 2 * np.outer(n, n) for n in map(np.asarray, symmetry.mirror_normals)]
    unique: list[np.ndarray] = []
    for m in rotations[1:] + [r @ m for r in rotations for m in mirrors]:
        if not any(np.allclose(m, u, atol=1e-9) for u in [np.eye(3), *unique]):
            unique.append(m)
    return tuple(unique)


@dataclass(frozen=True, eq=False)
class TrainShape:
    """One shape in NCC: real (points (N, 3) float32) or generated (a mesh to sample);
    symmetries: its symmetry_maps (exact for generated shapes, assumed for real ones)."""

    shape_id: str
    source: str  # "real" or "generated"
    points: np.ndarray | None = None
    mesh: Shape | None = None
    symmetries: tuple[np.ndarray, ...] = ()

    def sample(self, n: int, rng: np.random.Generator) -> np.ndarray:
        """(n, 3) float32 points of the surface, NCC."""
        if self.mesh is not None:
            return self.mesh.sample(n, seed=int(rng.integers(2**31)))
        pts = self.points
        assert pts is not None  # a shape has a mesh or points
        return pts[rng.choice(len(pts), size=min(n, len(pts)), replace=False)]


def normalise(xyz: np.ndarray) -> np.ndarray:
    """Bounding box centred at the origin, diagonal 1 (float32)."""
    xyz = np.asarray(xyz, np.float64)
    lo, hi = xyz.min(0), xyz.max(0)
    return ((xyz - (lo + hi) / 2) / np.linalg.norm(hi - lo)).astype(np.float32)


def load_real(
    folder: Path, category: str, val_count: int
) -> tuple[list[TrainShape], list[TrainShape]]:
    """(training, validation) real shapes of folder (*.npy, sorted by name; the last are val).
    A folder of train/ val/ test/ sub-folders (PointFlow's layout) gives all of their shapes,
    sorted by name likewise (service.catalog.model_files)."""
    files = [f for f in model_files(Path(folder)) if f.suffix.lower() == ".npy"]
    if len(files) <= val_count:
        raise ValueError(f"{folder} has {len(files)} shapes: too few to hold out {val_count}")
    sym = symmetry_maps(ASSUMED_SYMMETRY[category])
    shapes = [TrainShape(f.stem, "real", normalise(np.load(f)), None, sym) for f in files]
    return shapes[:-val_count], shapes[-val_count:]


def generated(category: str, count: int, first_seed: int) -> list[TrainShape]:
    """Generated shapes with seeds first_seed, first_seed + 1, ..."""
    shapes = []
    for seed in range(first_seed, first_seed + count):
        mesh = generate(category, seed)
        sym = symmetry_maps(mesh.symmetry)
        shapes.append(TrainShape(f"gen-{category}-{seed}", "generated", None, mesh, sym))
    return shapes


def fixed_samples(shapes: list[TrainShape], n: int, seed: int) -> np.ndarray:
    """(len(shapes), n, 3) float32: one reproducible sample per shape (for the matrix D)."""
    return np.stack([s.sample(n, np.random.default_rng([seed, i])) for i, s in enumerate(shapes)])


@dataclass(frozen=True)
class View:
    """An augmented cloud: xyz (N, 3) float32 = rot @ (ncc + noise) + trans; ncc (N, 3) clean."""

    xyz: np.ndarray
    ncc: np.ndarray
    rot: np.ndarray
    trans: np.ndarray
    shape_index: int


def visible(xyz: np.ndarray, camera: np.ndarray) -> np.ndarray:
    """Indices of the points seen from camera: Open3D's hidden-point removal (Katz et al. 2007)
    with the radius of service/pointcloud/views.py (100 x the diameter)."""
    import open3d as o3d

    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(xyz.astype(np.float64)))
    diameter = float(np.linalg.norm(xyz.max(0) - xyz.min(0)))
    _, idx = pcd.hidden_point_removal(camera.astype(np.float64), 100.0 * diameter)
    return np.sort(np.asarray(idx, dtype=np.int64))


def camera(rng: np.random.Generator, elevation_deg: tuple[float, float], distance: float):
    """A viewpoint at `distance` from the origin, random azimuth, elevation in the range (y up)."""
    azimuth = rng.uniform(0.0, 2 * np.pi)
    elevation = np.radians(rng.uniform(*elevation_deg))
    c = np.cos(elevation)
    return distance * np.array([c * np.cos(azimuth), np.sin(elevation), c * np.sin(azimuth)])


def thin(ncc: np.ndarray, rng: np.random.Generator, aug: AugmentConfig) -> np.ndarray:
    """Density change: a random fraction in [density_min, 1], and a linear density ramp along
    a random direction that keeps between 1 - g and all of the points (g <= density_gradient)."""
    keep = rng.random(len(ncc)) < rng.uniform(aug.density_min, 1.0)
    if aug.density_gradient > 0:
        u = random_rotation(rng)[:, 0]
        t = ncc @ u
        ramp = (t - t.min()) / max(float(np.ptp(t)), 1e-9)
        keep &= rng.random(len(ncc)) >= rng.uniform(0, aug.density_gradient) * ramp
    return ncc[keep] if keep.sum() >= 0.1 * len(ncc) else ncc


def partial(ncc: np.ndarray, rng: np.random.Generator, aug: AugmentConfig) -> np.ndarray:
    """What a random viewpoint sees; the full cloud when no view shows min_visible of it."""
    for _ in range(VIEW_TRIES):
        idx = visible(ncc, camera(rng, aug.view_elevation_deg, aug.view_distance))
        if len(idx) >= aug.min_visible * len(ncc):
            return ncc[idx]
    return ncc


def augment(
    ncc: np.ndarray, shape_index: int, rng: np.random.Generator, aug: AugmentConfig
) -> View:
    """One view of the NCC points ncc (N, 3): density, partial view, noise, then pose."""
    ncc = thin(ncc, rng, aug)
    if rng.random() < aug.partial_prob:
        ncc = partial(ncc, rng, aug)
    noisy = ncc + rng.normal(scale=rng.uniform(0, aug.noise_max), size=ncc.shape)
    rot = random_rotation(rng) if aug.rotate else np.eye(3)
    trans = rng.uniform(-aug.translation, aug.translation, size=3)
    xyz = (noisy @ rot.T + trans).astype(np.float32)
    return View(xyz, ncc.astype(np.float32), rot, trans, shape_index)

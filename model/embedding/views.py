"""Training views of the database shapes and their frozen features, cached under .cache/.

Each database shape (canonical pose, data units) gives view 0, itself whole and unmoved (what a
catalog's index encodes), then `full` views (5,000 points, random pose) and `partial` views
(hidden-point removal, noise, random pose), drawn with the eval's own functions
(service/pointcloud/views.py) from streams of their own: [VIEW_STREAM, category no., shape, view],
which the eval's query streams ([seed, category no., query, draw, table]) never use.
"""

from __future__ import annotations

import hashlib
import json
import logging
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from model.embedding.frozen import FrozenEncoder
from service.features.base import category_scale
from service.pointcloud.views import diagonal, partial_view, posed, random_pose, subsample

log = logging.getLogger("corsair.embedding")
VIEW_STREAM = 28_001
CACHE = Path(".cache/embedding")


@dataclass(frozen=True)
class ViewFeatures:
    """features (shapes, 1 + full + partial, dim) float32; view 0 whole, then full, then
    partial views."""

    features: np.ndarray
    full: int
    partial: int

    @property
    def full_views(self) -> slice:
        return slice(0, 1 + self.full)

    @property
    def partial_views(self) -> slice:
        return slice(1 + self.full, 1 + self.full + self.partial)


def shape_views(xyz, rng, scale, full: int, partial: int, n_points=5_000, noise=0.005):
    """[xyz, full posed subsamples..., partial posed views...] of one canonical shape."""
    out = [xyz]
    for _ in range(full):
        rot, trans = random_pose(rng, scale)
        out.append(posed(subsample(xyz, n_points, rng), rot, trans))
    for _ in range(partial):
        view = partial_view(xyz, rng, noise, n_points)
        rot, trans = random_pose(rng, scale)
        out.append(posed(view, rot, trans))
    return out


def view_features(
    encoder: FrozenEncoder, shapes: list[np.ndarray], cat_no: int, full: int, partial: int
) -> ViewFeatures:
    """The frozen features of every view of every shape (data units; encoded at the shapes'
    category scale, as the service encodes a catalog and its queries)."""
    scale = category_scale(shapes)
    pose_scale = float(np.median([diagonal(x) for x in shapes]))
    rows = []
    for i, xyz in enumerate(shapes):
        rng = np.random.default_rng([VIEW_STREAM, cat_no, i])
        views = shape_views(xyz, rng, pose_scale, full, partial)
        rows.append([encoder.features(v / scale) for v in views])
    return ViewFeatures(np.asarray(rows, np.float32), full, partial)


def cached_view_features(
    encoder: FrozenEncoder, key: dict, shapes, cat_no: int, full: int, partial: int,
    cache: Path = CACHE,
) -> ViewFeatures:  # fmt: skip
    """view_features, stored under cache by a hash of key (shape ids, encoder, counts)."""
    stamp = json.dumps({**key, "full": full, "partial": partial, "cat_no": cat_no}, sort_keys=True)
    path = cache / f"views-{hashlib.sha256(stamp.encode()).hexdigest()[:16]}.npz"
    if path.is_file():
        log.info("reusing %s", path)
        return ViewFeatures(np.load(path)["features"], full, partial)
    out = view_features(encoder, shapes, cat_no, full, partial)
    path.parent.mkdir(parents=True, exist_ok=True)
    np.savez(path, features=out.features, key=stamp)
    return out

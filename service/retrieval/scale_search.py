"""The size of a model in the query, for requests with ``"scale": "estimate"``: a small search over
scales inside the re-ranking's aligned Chamfer distance (rerank.py).

For a scale s, the model posed as ``query ≈ s R model + p`` is scored as the re-ranking scores
it, with both terms in the query's units: the query -> model term looks the query up in the
model's field through (R / s), and its distances (model units) are multiplied by s; the model ->
query term maps the model's points by s R into the query's field. In query units a larger model
gains nothing by being larger, and a smaller one pays for every query point it leaves uncovered:
the query -> model term is a mean over the query, so a model shrunk onto the visible part of a
partial view leaves the rest of the view far from it. (In the model's units the opposite would
hold: a query shrunk to a dot near the surface scores zero.) The principal-axes (or upright yaw)
rotations do not depend on s; only the translation that maps the centroids does.

The scales are a geometric grid over the caller's prior range (SCALE_STEPS of them), and the
best is refined by a parabola through it and its neighbours in log s.
"""

import numpy as np

from service.geometry.distance import DistanceField
from service.geometry.kernels import HALF_TO_FLOAT
from service.jit import compiled

SCALE_STEPS = 9  # over [0.5, 2]: 19% apart; the registration's ICP polishes the rest
BACKWARD_WEIGHT = (
    1.0  # of the model -> query term when choosing s; 0.5 measured worse (docs/evaluation.md)
)
MAX_RANGE_RATIO = 16.0  # the widest prior range (hi / lo) a request may give


def scale_grid(lo: float, hi: float, steps: int = SCALE_STEPS) -> np.ndarray:
    """`steps` scales spaced evenly in log from lo to hi (one when lo == hi)."""
    if hi <= lo:
        return np.array([float(lo)])
    return np.geomspace(lo, hi, steps)


def scaled_chamfer(
    query_sub: np.ndarray,
    query_field: DistanceField,
    cad_sub: np.ndarray,
    cad_field: DistanceField,
    rot: np.ndarray,
    trans: np.ndarray,
    backward_poses: int,
) -> float:
    """rerank.aligned_chamfer for the poses ``query ≈ s R cad + p`` given as rot = s R (H, 3, 3),
    trans = p, in query units."""
    scale = float(np.cbrt(np.linalg.det(rot[0])))
    # m = R^T (x - p) / s: the field kernel's (x - p) @ M with M = R / s = rot / s^2.
    forward = forward_in_query_units(cad_field, query_sub, rot / scale**2, trans, scale)
    best = np.argsort(forward, kind="stable")[:backward_poses]
    rot, trans, forward = rot[best], trans[best], forward[best]
    # x = s R m + p, the kernel's (m - a) @ B with B = s R^T and a = -R^T p / s.
    inv_rot = np.transpose(rot, (0, 2, 1))
    inv_trans = -np.einsum("hij,hj->hi", inv_rot, trans) / scale**2
    backward = query_field.mean_distance(cad_sub, inv_rot, inv_trans)
    return float((forward + BACKWARD_WEIGHT * backward).min())


def forward_in_query_units(field: DistanceField, query_xyz, rot, trans, scale: float):
    """The truncated SCD (H,) of the query points in the model's field through the poses'
    (x - p) @ rot, in query units: each distance times `scale`, truncated at the field's own
    truncation in query units. A point beyond the field's reach counts as the whole truncation
    whatever the scale, so a shrunken model cannot make its misses cheap."""
    saturated = float(np.float16(field.truncate)) * (1.0 - 1e-3)
    return _field_mean_scaled(
        field._bits, field._origin, 1.0 / field.cell, field.truncate,
        np.ascontiguousarray(query_xyz, np.float64), np.ascontiguousarray(rot, np.float64),
        np.ascontiguousarray(trans, np.float64), HALF_TO_FLOAT, float(scale), saturated,
    )  # fmt: skip


_SIGNATURE = "f8[::1](u2[:, :, ::1], f8[::1], f8, f8, f8[:, ::1], f8[:, :, ::1], f8[:, ::1], "


@compiled(_SIGNATURE + "f8[::1], f8, f8)")
def _field_mean_scaled(grid, origin, inv_cell, truncate, points, rot, trans, half, scale, sat):
    """geometry.kernels.field_mean_distance with each value v counted as min(scale v,
    truncate), and a saturated one (v >= sat, or off the grid) as truncate."""
    nx, ny, nz = grid.shape
    out = np.empty(rot.shape[0])
    for h in range(rot.shape[0]):
        total = 0.0
        for s in range(points.shape[0]):
            dx = points[s, 0] - trans[h, 0]
            dy = points[s, 1] - trans[h, 1]
            dz = points[s, 2] - trans[h, 2]
            fi = np.rint(
                (dx * rot[h, 0, 0] + dy * rot[h, 1, 0] + dz * rot[h, 2, 0] - origin[0]) * inv_cell
            )
            fj = np.rint(
                (dx * rot[h, 0, 1] + dy * rot[h, 1, 1] + dz * rot[h, 2, 1] - origin[1]) * inv_cell
            )
            fk = np.rint(
                (dx * rot[h, 0, 2] + dy * rot[h, 1, 2] + dz * rot[h, 2, 2] - origin[2]) * inv_cell
            )
            value = truncate
            if 0.0 <= fi < nx and 0.0 <= fj < ny and 0.0 <= fk < nz:
                v = half[grid[int(fi), int(fj), int(fk)]]
                if v < sat:
                    value = min(scale * v, truncate)
            total += value
        out[h] = total / points.shape[0]
    return out


def best_scale(
    query_sub: np.ndarray,
    query_field: DistanceField,
    cad_sub: np.ndarray,
    cad_field: DistanceField,
    rot: np.ndarray,
    trans: np.ndarray,
    centre: np.ndarray,
    scales: np.ndarray,
    backward_poses: int = 6,
) -> tuple[float, float]:
    """(s, its aligned Chamfer distance in query units), the lowest over `scales` refined in log
    s. rot, trans: the unit-scale alignment poses ``query ≈ R cad + p`` mapping the model's
    centroid onto the query's (`centre`), re-centred for each s."""

    def chamfer_at(s: float) -> float:
        # The centroids still meet: p_s = c - s R m_c = c + s (p - c).
        trans_s = centre + s * (trans - centre)
        return scaled_chamfer(
            query_sub, query_field, cad_sub, cad_field, s * rot, trans_s, backward_poses
        )

    values = np.array([chamfer_at(float(s)) for s in scales])
    i = int(np.argmin(values))
    s, value = float(scales[i]), float(values[i])
    if 0 < i < len(scales) - 1:
        refined = _parabola_vertex(np.log(scales[i - 1 : i + 2]), values[i - 1 : i + 2])
        if refined is not None:
            s2 = float(np.exp(refined))
            v2 = chamfer_at(s2)
            if v2 < value:
                s, value = s2, v2
    return s, value


def _parabola_vertex(x: np.ndarray, y: np.ndarray) -> float | None:
    """The vertex of the parabola through three points, when it is a minimum between them."""
    denom = (x[0] - x[1]) * (x[0] - x[2]) * (x[1] - x[2])
    a = (x[2] * (y[1] - y[0]) + x[1] * (y[0] - y[2]) + x[0] * (y[2] - y[1])) / denom
    b = (x[2] ** 2 * (y[0] - y[1]) + x[1] ** 2 * (y[2] - y[0]) + x[0] ** 2 * (y[1] - y[2])) / denom
    if not a > 0:
        return None
    vertex = -b / (2 * a)
    return float(vertex) if x[0] <= vertex <= x[2] else None

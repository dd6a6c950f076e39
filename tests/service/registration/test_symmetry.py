import numpy as np
import pytest

from model.shapes import generate
from service.features.classical import ClassicalExtractor
from service.geometry.rigid import random_rotation
from service.registration.symmetry import cyclic_order, part_mappings, segment


def mirror_invariant_features(canonical_xyz):
    """Features equal at a point and at its mirror image about x = 0: the ambiguity Alg. 1 uses."""
    return np.c_[np.abs(canonical_xyz[:, 0]), canonical_xyz[:, 1:]].astype(np.float32)


def _posed_chair(seed):
    rng = np.random.default_rng(seed)
    canonical = generate("chair", seed).sample(3000, seed=seed)
    rot = random_rotation(rng)
    return canonical, canonical @ rot.T, rot


def _check_mirror_split(seg, canonical, rot, max_angle_deg, min_agreement):
    sizes = np.bincount(seg.labels, minlength=2)
    assert abs(sizes[0] - sizes[1]) < 0.1 * sizes.sum()
    # The G-means decision boundary is the bisector plane of the two centres: its normal, taken
    # back to the canonical frame, must be the chair's mirror normal (x).
    normal = rot.T @ (seg.centres[0] - seg.centres[1])
    normal /= np.linalg.norm(normal)
    assert np.degrees(np.arccos(abs(normal[0]))) < max_angle_deg
    left = canonical[:, 0] > 0
    agreement = max((left == (seg.labels == 0)).mean(), (left == (seg.labels == 1)).mean())
    assert agreement > min_agreement


@pytest.mark.parametrize("seed", [0, 1, 2, 3])
def test_mirror_symmetric_chair_splits_into_halves_at_its_plane(seed):
    canonical, posed, rot = _posed_chair(seed)
    feats = mirror_invariant_features(canonical)
    seg = segment(posed, feats, 2, n_seeds=32, neighbours=16, rng=np.random.default_rng(0))
    _check_mirror_split(seg, canonical, rot, max_angle_deg=5, min_agreement=0.97)


@pytest.mark.parametrize("seed", [1, 2, 4])
def test_fpfh_features_find_the_mirror_plane_too(seed):
    canonical, posed, rot = _posed_chair(seed)
    feats = ClassicalExtractor().extract(posed)
    seg = segment(
        feats.xyz, feats.local, 2, n_seeds=32, neighbours=16, rng=np.random.default_rng(0)
    )
    _check_mirror_split(seg, feats.xyz @ rot, rot, max_angle_deg=15, min_agreement=0.93)


def test_same_seed_same_segmentation():
    _, posed, _ = _posed_chair(0)
    feats = np.abs(posed).astype(np.float32)
    a = segment(posed, feats, 2, 16, 16, np.random.default_rng(5))
    b = segment(posed, feats, 2, 16, 16, np.random.default_rng(5))
    assert np.array_equal(a.labels, b.labels)


def test_a_segmentation_holds_only_its_own_labels():
    # It is cached per CAD model: a view into the (seeds x points) labels of every candidate
    # split would keep all of them alive (32x the memory).
    _, posed, _ = _posed_chair(0)
    seg = segment(posed, np.abs(posed).astype(np.float32), 2, 32, 16, np.random.default_rng(0))
    assert seg.labels.base is None and seg.centres.base is None
    assert seg.labels.nbytes == len(posed) * seg.labels.itemsize


def test_segment_rejects_g_below_two():
    with pytest.raises(ValueError, match="g >= 2"):
        segment(np.zeros((10, 3)), np.zeros((10, 2)), 1, 4, 4, np.random.default_rng())


def test_two_parts_map_both_ways():
    maps = part_mappings(np.eye(3)[:2], np.eye(3)[:2])
    assert sorted(tuple(m) for m in maps) == [(0, 1), (1, 0)]


def test_four_parts_map_by_the_eight_rigid_cyclic_maps():
    square = np.array([[1, 0, 0], [0, 0, 1], [-1, 0, 0], [0, 0, -1]], float)
    shuffled = square[[2, 0, 3, 1]]
    maps = {tuple(m) for m in part_mappings(square, shuffled)}
    assert len(maps) == 8
    # Every map keeps neighbouring parts neighbouring (no part sent across the diagonal alone).
    order = cyclic_order(shuffled)
    pos = {int(p): i for i, p in enumerate(order)}
    for m in maps:
        steps = {(pos[m[(i + 1) % 4]] - pos[m[i]]) % 4 for i in range(4)}
        assert steps in ({1}, {3})

"""The descriptor head (model/embedding/): Chamfer targets, a fit on hand-made features that
learns the metric, checkpoints that rebuild the head, and the frozen encoder's features."""

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from model.embedding.fit import FitConfig, fit, targets  # noqa: E402
from model.embedding.frozen import FrozenEncoder  # noqa: E402
from model.embedding.head import load_head, save_head  # noqa: E402
from model.embedding.views import ViewFeatures  # noqa: E402
from model.shapes import generate  # noqa: E402
from service.features.classical import SHAPE_DIM  # noqa: E402


def test_targets_put_self_mass_on_the_shape_and_favour_its_chamfer_nearest():
    cd = np.array([[0.0, 0.1, 0.3], [0.1, 0.0, 0.2], [0.3, 0.2, 0.0]])
    t = targets(cd, self_mass=0.3, tau_scale=0.5, m=2)
    assert np.allclose(t.sum(1), 1.0) and np.allclose(np.diag(t), 0.3)
    assert t[0, 1] > t[0, 2] and t[2, 1] > t[2, 0]


def _toy_views(rng, shapes=12, views=6, dim=60):
    """Shapes on a line (position = their 'Chamfer' coordinate); views carry it, with noise, in
    10 of their columns, among distractors; the last SHAPE_DIM columns stand for the
    distribution."""
    pos = np.sort(rng.uniform(0, 1, shapes))
    feats = rng.normal(size=(shapes, views, dim)).astype(np.float32)
    feats[:, :, :10] = pos[:, None, None] + 0.01 * rng.normal(size=(shapes, views, 10))
    return ViewFeatures(feats, full=views // 2 - 1, partial=views // 2), np.abs(pos[:, None] - pos)


def test_fit_learns_to_rank_by_the_chamfer_matrix_and_its_checkpoint_rebuilds_it(tmp_path):
    torch.set_num_threads(1)  # tiny matrices: threads only add overhead
    views, cd = _toy_views(np.random.default_rng(0), dim=20 + SHAPE_DIM)
    head, history = fit(views, cd, config=FitConfig(steps=150, anchors=32))
    assert history[-1] < history[0]
    catalog = head.embed(views.features[:, 0])
    # Each view's 3 nearest models lie among its shape's 5 Chamfer-nearest (itself included).
    hits = [
        len(set(np.argsort(np.linalg.norm(catalog - e, axis=1))[:3]) & set(np.argsort(cd[s])[:5]))
        for s in range(len(cd))
        for e in head.embed(views.features[s, 1:])
    ]
    assert np.mean(hits) >= 2.7
    save_head(tmp_path / "head.pt", head, {"note": 1})
    again, extra = load_head(tmp_path / "head.pt")
    assert extra == {"note": 1}
    assert np.array_equal(again.embed(views.features[:, 0]), catalog)


def test_the_frozen_encoder_gives_pooled_levels_and_the_shape_distribution():
    encoder = FrozenEncoder.shipped("chair")
    xyz = generate("chair", 3).sample(3000, seed=0)
    f = encoder.features(xyz)
    assert f.shape == (encoder.dim,) and np.all(np.isfinite(f))
    assert np.array_equal(f, encoder.features(xyz))  # deterministic
    moved = encoder.features(xyz + np.float32(0.3))  # a translation changes the voxels only
    assert np.allclose(f[encoder.shape_slice], moved[encoder.shape_slice], atol=0.05)


def test_the_hand_made_ablation_keeps_only_the_distribution_columns():
    encoder = FrozenEncoder.shipped("table", fine_d2=True)
    xyz = generate("table", 5).sample(3000, seed=0)
    hand = encoder.hand_made()
    assert hand.dim == encoder.shape_dim == SHAPE_DIM + 64
    assert np.array_equal(hand.features(xyz), encoder.features(xyz)[encoder.shape_slice])
    assert np.array_equal(
        hand.features(xyz)[hand.served_slice], encoder.features(xyz)[encoder.served_slice]
    )

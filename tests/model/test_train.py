"""Training: losses on hand-made features, pair mining in NCC, the Chamfer matrix and its cache,
augmentation, and a 3-step run through `corsair train` that resumes, exports and serves."""

import json

import numpy as np
import pytest

torch = pytest.importorskip("torch")
pytest.importorskip("onnx")

from typer.testing import CliRunner  # noqa: E402

from model.train import chamfer, pairs  # noqa: E402
from model.train.checkpoint import latest_checkpoint, load_state  # noqa: E402
from model.train.config import AugmentConfig, TrainConfig, load_config  # noqa: E402
from model.train.data import augment, generated  # noqa: E402
from model.train.losses import contrastive_terms, hardest_negative, triplet_loss  # noqa: E402
from service.cli import command_line  # noqa: E402
from service.features.learned import LearnedExtractor  # noqa: E402

app = command_line()


def _unit(rows):
    t = torch.tensor(rows, dtype=torch.float32)
    return torch.nn.functional.normalize(t, dim=1).requires_grad_(True)


def test_contrastive_positives_within_p_pos_and_negatives_beyond_p_neg_cost_nothing():
    a = _unit([[1.0, 0.0], [0.0, 1.0]])
    close = _unit([[1.0, 0.05], [0.05, 1.0]])  # distance about 0.05 < p+ = 0.1
    opposite = _unit([[-1.0, 0.0], [0.0, -1.0]])  # distance 2 > p- = 1.5
    pos, neg = torch.tensor([[0, 0], [1, 1]]), torch.tensor([[0, 0], [1, 1]])
    pos_loss, _ = contrastive_terms(a, close, pos, neg[:0])
    _, neg_loss = contrastive_terms(a, opposite, pos[:0], neg)
    assert pos_loss.item() == 0.0 and neg_loss.item() == 0.0


def test_contrastive_gradients_pull_positives_together_and_push_negatives_apart():
    a, b = _unit([[1.0, 0.0]]), _unit([[0.0, 1.0]])  # distance sqrt(2): a bad positive...
    pos_loss, _ = contrastive_terms(a, b, torch.tensor([[0, 0]]), torch.zeros((0, 2), dtype=int))
    pos_loss.backward()
    assert pos_loss.item() == pytest.approx((2**0.5 - 0.1) ** 2, rel=1e-5)
    assert a.grad[0, 1] < 0  # ... pulled towards b
    a, b = _unit([[1.0, 0.0]]), _unit([[1.0, 0.1]])  # ... and a negative too close
    _, neg_loss = contrastive_terms(a, b, torch.zeros((0, 2), dtype=int), torch.tensor([[0, 0]]))
    neg_loss.backward()
    assert neg_loss.item() > 0 and a.grad[0, 1] > 0  # pushed away from b


def test_hardest_negative_takes_the_nearest_allowed_candidate():
    anchors = _unit([[1.0, 0.0]])
    cands = _unit([[1.0, 0.0], [0.0, 1.0], [-1.0, 0.0]])  # identical (masked), sqrt(2), 2
    allowed = torch.tensor([[False, True, True]])
    loss = hardest_negative(anchors, cands, allowed, p_neg=1.5)
    assert loss.item() == pytest.approx((1.5 - 2**0.5) ** 2, rel=1e-5)
    loss.backward()
    assert torch.isfinite(anchors.grad).all() and anchors.grad.abs().sum() > 0
    assert hardest_negative(anchors, cands, torch.zeros_like(allowed)).item() == 0.0


def test_triplet_loss_has_margin_one():
    y, n = _unit([[1.0, 0.0]]), _unit([[-1.0, 0.0]])
    assert triplet_loss(y, y, n).item() == 0.0  # d_n - d_p = 2 > 1
    assert triplet_loss(y, n, y).item() == pytest.approx(3.0)  # 1 + 2 - 0


def test_positive_pairs_lie_within_tau_in_ncc_and_a_far_shape_gives_none():
    rng = np.random.default_rng(0)
    y = rng.uniform(-0.5, 0.5, size=(400, 3))
    p = y + rng.normal(scale=0.01, size=y.shape)
    tau = 0.03
    found = pairs.positive_pairs(y, p, tau, 10_000, rng)
    assert len(found) >= 300
    assert (np.linalg.norm(y[found[:, 0]] - p[found[:, 1]], axis=1) < tau).all()
    assert len(pairs.positive_pairs(y, p + 5.0, tau, 10_000, rng)) == 0  # N: nothing near
    capped = pairs.positive_pairs(y, p, tau, 50, rng)
    assert len(capped) == 50
    neg = pairs.negative_pairs(y, p, 200, 0.09, rng)
    assert len(neg) > 100 and (np.linalg.norm(y[neg[:, 0]] - p[neg[:, 1]], axis=1) >= 0.09).all()


def test_negatives_are_never_a_symmetric_image_of_their_anchor():
    chair = generated("chair", 1, 0)[0]
    (mirror,) = chair.symmetries  # x -> -x, exactly
    assert np.allclose(mirror, np.diag([-1.0, 1.0, 1.0]))
    anchor = np.array([[0.3, 0.0, 0.1]])
    cands = np.array([[-0.3, 0.0, 0.1], [0.3, 0.0, 0.1], [0.0, 0.4, 0.0]])
    plain = pairs.far_mask(anchor, cands, 0.09)
    assert plain.tolist() == [[True, False, True]]
    assert pairs.far_mask(anchor, cands, 0.09, chair.symmetries).tolist() == [[False, False, True]]
    rng = np.random.default_rng(0)
    y = rng.uniform(-0.5, 0.5, size=(300, 3))
    neg = pairs.negative_pairs(y, y, 500, 0.09, rng, chair.symmetries)
    assert (np.linalg.norm(y[neg[:, 0]] * [-1, 1, 1] - y[neg[:, 1]], axis=1) >= 0.09).all()


def test_global_sets_follow_rank_and_chamfer_thresholds():
    x = np.array([0.0, 0.01, 0.02, 0.5, 0.9, 1.0, 1.1, 1.2, 1.3, 1.4])
    dist = np.abs(x[:, None] - x[None, :])
    sets = pairs.global_sets(dist, tau_pos=0.2, tau_neg=0.5, delta_pos=0.015, delta_neg=1.05)
    assert sets.positives[0].tolist() == [1]  # ranks 1-2 are 1, 2; only 1 within delta+
    assert set(sets.negatives[0]) == {6, 7, 8, 9}  # ranks >= 5 are 5..9; 5 is only 1.0 away
    assert 3 not in sets.anchors  # nothing within 0.015 of shape 3


def test_chamfer_matrix_is_symmetric_with_zero_diagonal_and_cached(tmp_path, monkeypatch):
    from scipy.spatial import cKDTree

    rng = np.random.default_rng(1)
    clouds = rng.normal(size=(4, 200, 3)).astype(np.float32)
    d = chamfer.cached_chamfer_matrix(tmp_path, clouds, queries=200)
    assert np.allclose(d, d.T) and np.all(np.diag(d) == 0) and (d[~np.eye(4, dtype=bool)] > 0).all()
    a, b = clouds[0], clouds[1]
    exact = cKDTree(b).query(a)[0].mean() + cKDTree(a).query(b)[0].mean()
    assert d[0, 1] == pytest.approx(exact, rel=1e-5)
    assert len(list(tmp_path.glob("chamfer-*.npy"))) == 1

    def fail(*args, **kwargs):
        raise AssertionError("recomputed despite the cache")

    monkeypatch.setattr(chamfer, "chamfer_matrix", fail)
    assert np.array_equal(chamfer.cached_chamfer_matrix(tmp_path, clouds, queries=200), d)


def test_augment_keeps_the_clean_ncc_of_every_posed_point():
    shape = generated("chair", 1, 0)[0]
    rng = np.random.default_rng(0)
    ncc = shape.sample(3000, rng)
    aug = AugmentConfig(partial_prob=1.0, noise_max=0.0)
    view = augment(ncc, 0, rng, aug)
    assert len(view.xyz) < len(ncc)  # thinned and cut to one view
    assert np.allclose(view.xyz, view.ncc @ view.rot.T + view.trans, atol=1e-5)
    assert np.allclose(view.rot @ view.rot.T, np.eye(3), atol=1e-6)
    assert (np.abs(view.trans) <= 0.5).all()


def test_config_files_load_and_reject_unknown_fields(tmp_path):
    path = tmp_path / "c.json"
    path.write_text(json.dumps({"steps": 7, "loss": {"hardest_negative": False}}))
    cfg = load_config(path, category="table")
    assert (cfg.steps, cfg.category, cfg.loss.hardest_negative) == (7, "table", False)
    assert cfg.loss.p_pos == 0.1 and cfg.loss.p_neg == 1.5 and cfg.pairs.tau_pos == 0.1
    path.write_text(json.dumps({"loss": {"p_plus": 0.2}}))
    with pytest.raises(ValueError, match="p_plus"):
        load_config(path)


TINY = {
    "batch": 1,
    "log_every": 1,
    "checkpoint_every": 2,
    "data": {"real_path": None, "generated": 4, "points": 1500, "chamfer_points": 256},
    "pairs": {"delta_pos": 1.0, "delta_neg": 0.0, "tau_pos": 0.5, "max_positive_pairs": 256},
    "loss": {"hardest_candidates": 128},
    "val": {"max_pairs": 1, "every": 100, "fpfh_baseline": False},
}


def test_three_steps_checkpoint_resume_export_and_serve(tmp_path):
    config = tmp_path / "tiny.json"
    tiny = TINY | {"data": TINY["data"] | {"cache_dir": str(tmp_path / "cache")}}
    config.write_text(json.dumps(tiny))
    out, runner = tmp_path / "run", CliRunner()
    args = ["train", "--category", "chair", "--config", str(config), "--out", str(out)]
    result = runner.invoke(app, [*args, "--steps", "3"])
    assert result.exit_code == 0, result.output
    first = latest_checkpoint(out)
    assert first.name == "step-0000003.pt"
    _, saved, extra = load_state(first)
    assert extra["step"] == 3 and saved == TrainConfig.model_validate(tiny | {"steps": 3})
    assert [h["step"] for h in extra["history"]] == [0, 3]
    assert len((out / "metrics.jsonl").read_text().splitlines()) == 5  # 3 steps, 2 validations

    refused = runner.invoke(app, [*args, "--steps", "3"])
    assert refused.exit_code == 1 and "--resume" in refused.output
    resumed = runner.invoke(app, [*args, "--steps", "4", "--resume"])
    assert resumed.exit_code == 0, resumed.output
    _, config4, extra4 = load_state(latest_checkpoint(out))
    assert extra4["step"] == 4 and config4 == saved.model_copy(update={"steps": 4})

    onnx = tmp_path / "trained.onnx"
    exported = runner.invoke(app, ["export", "--checkpoint", str(first), "--out", str(onnx)])
    assert exported.exit_code == 0, exported.output
    extractor = LearnedExtractor(onnx)
    m = extractor.manifest
    assert m["trained"] and m["training"]["step"] == 3 and m["training"]["config"]["steps"] == 3
    assert m["architecture"]["name"] == "resunet-small"
    feats = extractor.extract(generated("chair", 1, 7)[0].sample(2000, np.random.default_rng(0)))
    assert feats.local.shape == (len(feats.xyz), 32) and feats.global_.shape == (256,)


def test_embedding_stage_trains_only_the_head_of_a_local_stage_checkpoint(tmp_path):
    tiny = TINY | {"data": TINY["data"] | {"cache_dir": str(tmp_path / "cache")}}
    local = tmp_path / "local.json"
    local.write_text(json.dumps(tiny | {"loss": TINY["loss"] | {"triplet_weight": 0.0}}))
    runner = CliRunner()
    base = ["train", "--category", "chair", "--steps", "2"]
    result = runner.invoke(app, [*base, "--config", str(local), "--out", str(tmp_path / "a")])
    assert result.exit_code == 0, result.output
    start = latest_checkpoint(tmp_path / "a")

    stage = tiny | {"init_from": str(start), "train": "embedding"}
    stage["val"] = TINY["val"] | {"best_metric": "precision_at_m"}
    (tmp_path / "b.json").write_text(json.dumps(stage))
    args = [*base, "--config", str(tmp_path / "b.json"), "--out", str(tmp_path / "b")]
    result = runner.invoke(app, args)
    assert result.exit_code == 0, result.output
    before, _, _ = load_state(start)
    after, saved, _ = load_state(latest_checkpoint(tmp_path / "b"))
    assert saved.train == "embedding" and (tmp_path / "b" / "best.pt").is_file()
    old, new = before.state_dict(), after.state_dict()
    head = [k for k in new if k.startswith("embedding.")]
    assert head and all(not torch.equal(old[k], new[k]) for k in head if k.endswith("weight"))
    # The frozen encoder, BatchNorm running statistics included, is bit-identical.
    assert all(torch.equal(old[k], new[k]) for k in new if not k.startswith("embedding."))

    stage["architecture"] = "resunet"
    (tmp_path / "c.json").write_text(json.dumps(stage))
    args = [*base, "--config", str(tmp_path / "c.json"), "--out", str(tmp_path / "c")]
    result = runner.invoke(app, args)
    assert result.exit_code == 1 and "init_from" in result.output


def test_a_final_fit_trains_on_the_held_out_real_shapes_and_still_validates_on_them(tmp_path):
    from model.shapes import generate
    from model.train.loop import build_data

    folder = tmp_path / "pc15k" / "03001627"
    folder.mkdir(parents=True)
    for i in range(7):
        np.save(folder / f"s{i}.npy", generate("chair", i).sample(1500, seed=i))
    data = {"real_path": str(tmp_path / "pc15k"), "val_per_category": 2, "generated": 0,
            "points": 800, "chamfer_points": 128, "chamfer_queries": 32,
            "cache_dir": str(tmp_path / "cache")}  # fmt: skip
    split = build_data(TrainConfig(data=data))
    final = build_data(TrainConfig(data={**data, "final_fit": True}))
    assert [s.shape_id for s in split.shapes] == [f"s{i}" for i in range(5)]
    assert [s.shape_id for s in final.shapes] == [f"s{i}" for i in range(7)]
    assert split.summary["real_train"] == 5 and not split.summary["final_fit"]
    assert final.summary["real_train"] == 7 and final.summary["final_fit"]
    # the same watched queries against the same database: validations stay comparable
    queries = final.summary["validation_queries"]
    assert queries == split.summary["validation_queries"] == ["s5", "s6"]
    assert len(final.validation.database) == len(split.validation.database) == 5

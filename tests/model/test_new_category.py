"""A new category from a folder of shape files (`corsair train --source DIR --minutes M`): the
split, the budget, the prefetching workers, and a run on generated shapes written as .npy, .ply
and .obj files that ends within its budget with a model the service serves."""

import json
import time

import numpy as np
import pytest

pytest.importorskip("torch")
pytest.importorskip("onnx")

from typer.testing import CliRunner  # noqa: E402

from model.shapes import generate, write_obj  # noqa: E402
from model.train.config import TrainConfig  # noqa: E402
from model.train.loop import build_data, sampler  # noqa: E402
from model.train.plan import Budget  # noqa: E402
from model.train.prefetch import Prefetch  # noqa: E402
from model.train.source import holdout_count, load_source  # noqa: E402
from service.cli import command_line  # noqa: E402
from service.features.classical import SHAPE_DIM  # noqa: E402
from service.features.learned import LearnedExtractor  # noqa: E402

app = command_line()
BUDGET_MINUTES = 0.4
# Small clouds and a loose P_G / N_G, so that 6 training shapes give triplets at once.
TINY = {
    "batch": 1,
    "data": {"points": 1500, "chamfer_points": 256},
    "pairs": {"delta_pos": 1.0, "delta_neg": 0.0, "tau_pos": 0.5, "max_positive_pairs": 256},
    "loss": {"hardest_candidates": 128},
    "val": {"fpfh_baseline": False},
}


def _folder(tmp_path, count: int = 9, formats: bool = True):
    """count generated chairs named s0, s1, ...: .npy clouds, and with formats s2 and s6 as .obj
    meshes, s3 and s8 as .ply clouds."""
    import open3d as o3d

    folder = tmp_path / "stools"
    folder.mkdir()
    for i in range(count):
        shape = generate("chair", i)
        path = folder / f"s{i}"
        if formats and i in (2, 6):
            write_obj(shape, path.with_suffix(".obj"))
        elif formats and i in (3, 8):
            cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(shape.sample(3000, i)))
            o3d.io.write_point_cloud(str(path.with_suffix(".ply")), cloud)
        else:
            np.save(path.with_suffix(".npy"), shape.sample(3000, i))
    return folder


def _tiny(tmp_path, source=None) -> TrainConfig:
    data = TINY["data"] | {"cache_dir": str(tmp_path / "cache"), "generated": 0}
    if source is not None:
        data["source"] = str(source)
    return TrainConfig.model_validate(TINY | {"category": "stool", "data": data})


def test_the_last_fifth_by_name_is_held_out_and_at_least_three():
    assert [holdout_count(n, 0.2, 3) for n in (6, 10, 15, 16, 70)] == [3, 3, 3, 4, 14]
    with pytest.raises(ValueError, match="at least 6 shape files"):
        holdout_count(5, 0.2, 3)


def test_a_new_category_needs_a_source_and_no_generated_shapes(tmp_path):
    with pytest.raises(ValueError, match="--source"):
        TrainConfig(category="stool")
    with pytest.raises(ValueError, match="generated"):
        TrainConfig.model_validate({"category": "stool", "data": {"source": str(tmp_path)}})
    assert TrainConfig(category="table").data.source is None  # a known one needs none


def test_shapes_of_any_format_are_read_in_ncc_and_split_by_name(tmp_path):
    split = load_source(_folder(tmp_path), "stool", mesh_points=2000)
    assert [s.shape_id for s in split.train] == [f"s{i}" for i in range(6)]
    assert [s.shape_id for s in split.held_out] == ["s6", "s7", "s8"]
    for shape in split.train + split.held_out:
        lo, hi = shape.points.min(0), shape.points.max(0)
        assert np.allclose((lo + hi) / 2, 0, atol=1e-6)  # bounding box centred,
        assert np.linalg.norm(hi - lo) == pytest.approx(1.0, abs=1e-5)  # diagonal 1
    assert len(split.train[2].points) == 2000  # the mesh s2.obj, sampled


def test_a_budget_decays_the_learning_rate_and_stops_in_time():
    budget = Budget(100, validations=3, final_lr_ratio=0.35)
    budget.begin(0, progress=False)
    assert budget.lr_factor(0) == pytest.approx(1.0, abs=0.01)
    assert not budget.validate(1) and not budget.last(1)
    budget.train_start -= budget.train_end - budget.train_start  # half the time spent
    assert budget.lr_factor(1) == pytest.approx(0.35**0.5, abs=0.01)
    assert budget.validate(2) and not budget.validate(3)  # the 1/4 and 2/4 marks: one validation
    spent = Budget(10, start=time.monotonic() - 11)
    assert spent.last(1)
    assert Budget(100, max_steps=5).last(5)


def test_prefetched_triplets_are_the_sampler_s_own(tmp_path):
    config = _tiny(tmp_path, _folder(tmp_path, 6, formats=False))
    draw = sampler(config, build_data(config))
    with Prefetch(draw, 1, workers=1, first=3) as ahead:
        got = [ahead.get(s)[0] for s in (3, 4)]
    for step, triplet in zip((3, 4), got, strict=True):
        (own,) = draw.step(step, 1)
        assert triplet.shapes == own.shapes
        assert np.array_equal(triplet.positives, own.positives)


def test_a_folder_trains_within_its_budget_into_a_served_model(tmp_path):
    folder, out = _folder(tmp_path), tmp_path / "run"
    config = tmp_path / "tiny.json"
    config.write_text(json.dumps(TINY | {"data": TINY["data"] | {"cache_dir": str(tmp_path)}}))
    args = ["train", "--category", "stool", "--source", str(folder), "--out", str(out)]
    args += ["--minutes", str(BUDGET_MINUTES), "--config", str(config)]
    start = time.monotonic()
    result = CliRunner().invoke(app, args)
    wall = time.monotonic() - start
    assert result.exit_code == 0, result.output
    assert wall < 60 * BUDGET_MINUTES + 10  # generous: the budget covers the whole command
    assert "CORSAIR_FEATURES__MODELS" in result.output and '"stool": ' in result.output
    assert f"corsair index build --category stool --source {folder}" in result.output

    split = json.loads((out / "split.json").read_text())
    assert not set(split["train"]) & set(split["held_out"])
    assert sorted(split["train"] + split["held_out"]) == [f"s{i}" for i in range(9)]
    extractor = LearnedExtractor(out / "stool.onnx")  # the manifest and its hash are checked
    training = extractor.manifest["training"]
    assert extractor.manifest["trained"] and training["step"] >= 1
    assert training["config"]["category"] == "stool" and training["budget_s"] == 24
    assert training["data"]["validation_queries"] == split["held_out"]  # validated, not trained
    feats = extractor.extract(generate("chair", 20).sample(2000, 0))
    assert feats.local.shape == (len(feats.xyz), 32) and feats.global_.shape == (SHAPE_DIM,)

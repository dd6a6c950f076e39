"""The shipped encoders in model/artifacts/: present, trained, served by default, and good enough
to register a posed copy of a shape (the service needs no torch for any of this)."""

import json
from pathlib import Path

import numpy as np
import pytest

from model.shapes import generate
from service.factories import get_engine, get_extractors
from service.features.learned import LearnedExtractor, read_manifest
from service.geometry.rigid import random_rotation, rotation_error_up_to_symmetry
from service.registration.params import RegisterOptions
from service.settings import Settings, shipped_models

ARTIFACTS = Path(__file__).resolve().parents[2] / "model" / "artifacts"
CATEGORIES = ("chair", "table")
G = {"chair": 2, "table": 4}


@pytest.mark.parametrize("category", CATEGORIES)
def test_each_category_ships_a_trained_model_with_its_recipe(category):
    onnx = ARTIFACTS / f"{category}.onnx"
    manifest = read_manifest(onnx)  # format, names and the sha256 of the weights are checked
    assert manifest["trained"] and manifest["input_features"] == "invariant"
    recipe = manifest["training"]
    assert recipe["config"]["category"] == category and recipe["config"]["seed"] == 0
    assert recipe["validation"]["inlier_ratio"] > 0 and recipe["data"]["real_train"] >= 0
    assert onnx.stat().st_size < 20 * 2**20  # the issue: tens of MB at most in total


def test_the_shipped_models_serve_their_categories_by_default(monkeypatch):
    monkeypatch.delenv("CORSAIR_FEATURES__MODELS", raising=False)  # tests/conftest.py sets it
    assert shipped_models(ARTIFACTS) == {c: ARTIFACTS / f"{c}.onnx" for c in CATEGORIES}
    extractors = get_extractors(Settings())
    for category in CATEGORIES:
        assert isinstance(extractors.for_category(category), LearnedExtractor)
    assert not isinstance(extractors.for_category("sofa"), LearnedExtractor)


@pytest.mark.parametrize("category,seed", [("chair", 11), ("chair", 12), ("table", 13)])
def test_a_posed_resampled_copy_registers_within_5_degrees(category, seed):
    settings = Settings(features={"models": {category: ARTIFACTS / f"{category}.onnx"}})
    extractor = get_extractors(settings).for_category(category)
    shape = generate(category, seed)
    rng = np.random.default_rng(seed)
    rot, trans = random_rotation(rng), rng.uniform(-0.5, 0.5, 3)
    query = shape.sample(5000, seed=seed + 1) @ rot.T + trans
    cad = extractor.extract(shape.sample(5000, seed=seed))
    result = get_engine(settings).register(
        extractor.extract(query), cad, G[category], RegisterOptions(seed=0)
    )
    assert rotation_error_up_to_symmetry(result.rotation, rot, shape.rotations_about_up()) < 5.0
    np.testing.assert_allclose(result.translation, trans, atol=0.05)


def test_the_manifests_are_plain_json_with_the_weights_hash():
    for category in CATEGORIES:
        manifest = json.loads((ARTIFACTS / f"{category}.manifest.json").read_text())
        assert len(manifest["weights"]["sha256"]) == 64


def test_the_service_with_its_defaults_registers_a_chair_with_the_shipped_model(
    tmp_path, monkeypatch
):
    """A newcomer's path: default settings, an index built by them, POST /register over HTTP."""
    from fastapi.testclient import TestClient

    from index.store import write_category
    from model.demo import build_generated
    from service.api.main import create_app

    monkeypatch.delenv("CORSAIR_FEATURES__MODELS", raising=False)
    settings = Settings(index_dir=tmp_path)
    extractors = get_extractors(settings)
    for category in CATEGORIES:
        data = build_generated(
            category, 6, extractors.for_category(category), G[category], progress=False
        )
        write_category(tmp_path, data)
    shape = generate("chair", 4)
    rng = np.random.default_rng(7)
    rot, trans = random_rotation(rng), rng.uniform(-0.5, 0.5, 3)
    points = shape.sample(5000, seed=99) @ rot.T + trans
    with TestClient(create_app(settings)) as client:
        health = client.get("/health").json()
        body = client.post("/register", json={"category": "chair", "points": points.tolist()})
    assert health["extractors"] == {c: "learned-resunet-small" for c in CATEGORIES}
    assert body.status_code == 200, body.text
    result = body.json()
    assert result["status"] == "ok" and result["cad_id"] == "demo-chair-0004"
    err = rotation_error_up_to_symmetry(np.array(result["R"]), rot, shape.rotations_about_up())
    assert err < 5.0 and np.linalg.norm(np.array(result["p"]) - trans) < 0.05

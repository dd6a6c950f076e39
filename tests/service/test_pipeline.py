import json
import os
import subprocess
import sys

import numpy as np
import pytest

from index.store import CadIndex
from model.shapes import generate
from service.errors import IndexMismatch, InvalidRequest
from service.features.learned import LearnedExtractor
from service.pipeline import Pipeline, unit_up
from service.settings import Settings

SCRIPT = """
import json, sys
import numpy as np
from model.shapes import generate
from service.pipeline import Pipeline
from service.geometry.rigid import random_rotation
from service.settings import Settings
pipeline = Pipeline.from_settings(Settings(index_dir=sys.argv[1]))
rot = random_rotation(np.random.default_rng(1))
points = generate("table", 3).sample(3000, seed=5) @ rot.T
out = pipeline.register(points, "table", seed=3)
r = out.best.result
print(json.dumps({"cad_id": out.best.cad_id, "R": r.rotation.tolist(), "p": r.translation.tolist(),
                  "scd": r.scd, "inliers": r.n_inliers}))
"""


def _run_with_threads(index_dir, threads: int) -> dict:
    env = {**os.environ}
    threaded = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")
    for var in (*threaded, "CORSAIR_LIMITS__REQUEST_THREADS"):  # the last: workers.py
        env[var] = str(threads)
    out = subprocess.run(
        [sys.executable, "-c", SCRIPT, str(index_dir)], env=env, capture_output=True, text=True
    )
    assert out.returncode == 0, out.stderr
    return json.loads(out.stdout.strip().splitlines()[-1])


def test_same_request_and_seed_is_bit_identical_with_one_or_two_threads(small_index):
    one, two = _run_with_threads(small_index, 1), _run_with_threads(small_index, 2)
    assert one == two


def test_a_named_model_skips_retrieval(settings):
    pipeline = Pipeline.from_settings(settings)
    points = generate("chair", 2).sample(2000, seed=9)
    out = pipeline.register(points, "chair", "demo-chair-0005", top_k=3)
    assert out.best.cad_id == "demo-chair-0005" and out.others == ()
    assert out.best.retrieval_distance is None and out.retrieval_margin is None


@pytest.mark.parametrize("top_k", [0, 11])
def test_top_k_out_of_range(settings, top_k):
    pipeline = Pipeline.from_settings(settings)
    points = generate("chair", 2).sample(2000, seed=9)
    with pytest.raises(InvalidRequest, match="top_k must be between 1 and 10"):
        pipeline.register(points, "chair", top_k=top_k)


def test_up_is_normalised():
    np.testing.assert_allclose(unit_up([0, 0, 2]), [0, 0, 1])


def test_each_category_is_encoded_by_its_own_extractor(per_category_settings, chair_model):
    pipeline = Pipeline.from_settings(per_category_settings)
    points = generate("chair", 2).sample(2000, seed=9)
    chair = pipeline.encode(points, "chair")
    np.testing.assert_allclose(chair.local, LearnedExtractor(chair_model).extract(points).local)
    assert chair.local.shape[1] == 16  # the exported model's local features
    table = pipeline.encode(generate("table", 2).sample(2000, seed=9), "table")
    assert table.local.shape[1] == 33  # FPFH
    assert pipeline.extractor_for("chair").name == "learned-resunet-small"
    assert pipeline.extractor_for("table").name == "classical-fpfh"


def test_an_index_built_per_category_is_served(per_category_settings):
    pipeline = Pipeline.from_settings(per_category_settings)
    index = pipeline.index.categories
    assert index["chair"].extractor == pipeline.extractor_for("chair").describe()
    assert index["table"].extractor["name"] == "classical-fpfh"
    table = generate("table", 2).sample(3000, seed=9)
    assert pipeline.retrieve(table, "table", k=1).hits[0].cad_id == "demo-table-0002"
    chair = generate("chair", 1).sample(3000, seed=9)
    assert len(pipeline.retrieve(chair, "chair", k=3).hits) == 3
    out = pipeline.register(chair, "chair", "demo-chair-0001", seed=0)  # untrained: any pose
    assert out.category == "chair" and out.status in ("ok", "low_confidence", "failed")


def test_a_classical_chair_index_is_refused_when_chairs_have_a_model(small_index, chair_model):
    settings = Settings(index_dir=small_index, features={"models": {"chair": chair_model}})
    with pytest.raises(IndexMismatch, match="category 'chair' was indexed with name='classical"):
        Pipeline.from_settings(settings)


def test_a_reload_of_a_mismatched_category_is_refused(per_category_settings, small_index):
    pipeline = Pipeline.from_settings(per_category_settings)
    served = pipeline.index
    with pytest.raises(IndexMismatch, match="category 'chair'.*learned-resunet-small"):
        pipeline.swap_index(CadIndex.load(small_index))
    assert pipeline.index is served

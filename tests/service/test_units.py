"""A catalog in millimetres works like one at ShapeNet scale: the service normalises inside and
answers in the caller's units."""

import numpy as np
import pytest

from index.store import CadIndex, write_category
from model.shapes import generate
from service.catalog import build_from_folder
from service.errors import InvalidPointCloud
from service.features.classical import ClassicalExtractor
from service.geometry.rigid import random_rotation, rotation_error_up_to_symmetry
from service.pipeline import Pipeline
from service.settings import Settings

MM = 1000.0  # the generator's unit-diagonal shapes, as if measured in millimetres


@pytest.fixture(scope="module")
def mm_pipeline(tmp_path_factory):
    source = tmp_path_factory.mktemp("cad_mm")
    for i in range(4):
        np.save(source / f"chair-{i}.npy", generate("chair", i).sample(4000, seed=i) * MM)
    index_dir = tmp_path_factory.mktemp("index_mm")
    write_category(
        index_dir, build_from_folder(source, "chair", ClassicalExtractor(), 2, progress=False)
    )
    return Pipeline.from_settings(Settings(index_dir=index_dir))


def test_the_category_records_its_scale(mm_pipeline):
    cat = mm_pipeline.index.categories["chair"]
    assert cat.scale == pytest.approx(MM, rel=0.02)
    # Stored models are canonical: about unit diagonal.
    xyz = cat.get("chair-2").xyz
    assert np.linalg.norm(xyz.max(0) - xyz.min(0)) == pytest.approx(1.0, rel=0.05)


def test_a_millimetre_query_gets_a_millimetre_pose(mm_pipeline):
    shape = generate("chair", 2)
    rng = np.random.default_rng(4)
    rot, trans = random_rotation(rng), rng.uniform(-500, 500, size=3)
    points = shape.sample(4000, seed=77) * MM @ rot.T + trans
    out = mm_pipeline.register(points, "chair", top_k=1)
    r = out.best.result
    assert out.status == "ok" and out.warnings == ()
    assert out.best.cad_id == "chair-2"
    assert rotation_error_up_to_symmetry(r.rotation, rot, [np.eye(3)]) < 3.0
    assert np.linalg.norm(r.translation - trans) < 20.0  # mm
    assert 1.0 < r.scd < 15.0  # mm: about half a voxel of 30 mm


def test_a_metre_query_against_a_millimetre_catalog_is_refused(mm_pipeline):
    metres = generate("chair", 1).sample(4000, seed=3)  # 1000x too small for this catalog
    with pytest.raises(InvalidPointCloud, match="is the cloud in the CAD models' units"):
        mm_pipeline.retrieve(metres, "chair")


def test_a_query_three_times_too_large_gets_a_warning(mm_pipeline):
    points = generate("chair", 1).sample(4000, seed=3) * MM * 3
    out = mm_pipeline.retrieve(points, "chair")
    assert any("same units" in w for w in out.warnings)


def test_the_scale_survives_a_reload(mm_pipeline):
    reloaded = CadIndex.load(mm_pipeline.settings.index_dir)
    assert reloaded.categories["chair"].scale == mm_pipeline.index.categories["chair"].scale

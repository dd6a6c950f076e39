import shutil
import threading

import pytest

from index.store import CadIndex, read_category
from model.shapes import generate
from service.errors import Conflict, InvalidRequest, UnknownCategory, UnknownModel
from service.library import CadLibrary, check_name
from service.pipeline import Pipeline
from service.settings import Settings


@pytest.fixture
def library(small_index, tmp_path) -> CadLibrary:
    """A library over a private copy of the test run's small index (8 chairs, 8 tables)."""
    index_dir = shutil.copytree(small_index, tmp_path / "index")
    settings = Settings(index_dir=index_dir, limits={"min_points": 32, "max_points": 20_000})
    return CadLibrary(Pipeline.from_settings(settings))


def _points(category="chair", seed=100, n=3000):
    return generate(category, seed).sample(n, seed=seed)


@pytest.mark.parametrize("name", ["a", "Chair_01", "x.y-z", "9" * 128])
def test_safe_names_pass(name):
    assert check_name("cad_id", name) == name


@pytest.mark.parametrize("name", ["", "../x", "a/b", "a\\b", ".hidden", "-x", "a b", "9" * 129])
def test_unsafe_names_are_refused(name):
    with pytest.raises(InvalidRequest, match="is not allowed: use 1 to 128 letters"):
        check_name("cad_id", name)


def test_add_swaps_in_a_new_index_and_leaves_the_old_snapshot_alone(library):
    before = library.pipeline.index
    chairs = before.categories["chair"]
    out = library.add("mine", "chair", _points(), symmetry_classes=1)
    assert out.created and not out.category_created and out.model.symmetry_classes == 1
    assert library.pipeline.index is not before
    assert "mine" in library.pipeline.index.categories["chair"]
    assert "mine" not in chairs and len(chairs) == 8  # requests in flight keep their snapshot
    assert library.pipeline.index.categories["table"] is before.categories["table"]
    again = library.add("mine", "chair", _points(seed=101))
    assert not again.created and len(library.pipeline.index.categories["chair"]) == 9


def test_a_new_category_takes_the_configured_or_the_given_g(library):
    assert library.add("s1", "sofa", _points()).category_created
    assert read_category(library.pipeline.settings.index_dir, "sofa").symmetry_classes == 2
    library.add("b1", "bench", _points(), symmetry_classes=4)
    assert read_category(library.pipeline.settings.index_dir, "bench").symmetry_classes == 4


def test_delete_the_last_model_removes_the_category(library):
    library.add("s1", "sofa", _points())
    assert library.delete("s1") == "sofa"
    assert "sofa" not in library.pipeline.index.categories
    assert "sofa" not in CadIndex.load(library.pipeline.settings.index_dir).categories
    with pytest.raises(UnknownCategory):
        library.models("sofa")


def test_lookups_name_what_is_missing_or_ambiguous(library):
    with pytest.raises(UnknownModel, match="cad_id 'nope' is not in the index"):
        library.get("nope")
    with pytest.raises(UnknownModel, match="cad_id 'nope' is not in category 'chair'"):
        library.delete("nope", "chair")
    library.add("demo-chair-0001", "table", _points("table"))
    with pytest.raises(Conflict, match=r"several categories \(chair, table\); pass \?category="):
        library.get("demo-chair-0001")
    assert library.get("demo-chair-0001", "table").category == "table"


def test_concurrent_writers_lose_nothing(library):
    threads = [
        threading.Thread(target=library.add, args=(f"t{i}", "chair", _points(seed=100 + i)))
        for i in range(4)
    ]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    ids = {f"t{i}" for i in range(4)}
    assert ids <= set(library.pipeline.index.categories["chair"].cad_ids)
    on_disk = CadIndex.load(library.pipeline.settings.index_dir).categories["chair"]
    assert ids <= set(on_disk.cad_ids) and len(on_disk) == 12


def test_a_model_is_encoded_and_recorded_with_its_categorys_extractor(
    per_category_settings, tmp_path
):
    index_dir = shutil.copytree(per_category_settings.index_dir, tmp_path / "index")
    settings = per_category_settings.model_copy(update={"index_dir": index_dir})
    library = CadLibrary(Pipeline.from_settings(settings))
    pipeline = library.pipeline
    chair = library.add("my-chair", "chair", _points("chair")).model
    assert chair.local.shape[1] == 16  # the chair model's features
    sofa = library.add("my-sofa", "sofa", _points("chair", seed=101))
    assert sofa.category_created and sofa.model.local.shape[1] == 33  # the default: FPFH
    on_disk = CadIndex.load(index_dir).categories
    assert on_disk["chair"].extractor == pipeline.extractor_for("chair").describe()
    assert on_disk["sofa"].extractor["name"] == "classical-fpfh"
    # The new category is served: a query is encoded by its extractor and retrieves the model.
    hits = pipeline.retrieve(_points("chair", seed=101), "sofa", k=1).hits
    assert hits[0].cad_id == "my-sofa"


def test_pages_of_the_listing_are_slices_of_the_whole_ordered_listing(library):
    total, everything = library.models()
    assert total == len(everything) == 16
    assert everything == sorted(everything, key=lambda m: (m.category, m.cad_id))
    for offset in range(0, 18):
        for limit in (1, 3, 7, 8, 9, 100):
            assert library.models(None, offset, limit) == (16, everything[offset : offset + limit])
    chairs = [m for m in everything if m.category == "chair"]
    assert library.models("chair", 2, 3) == (8, chairs[2:5])

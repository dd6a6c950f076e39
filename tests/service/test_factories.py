"""One feature extractor per category: a learned model where features.models names one, the
default backend elsewhere, each built once."""

import pytest

from service.factories import get_extractors
from service.features.learned import LearnedExtractor
from service.settings import Settings


def test_each_named_category_gets_its_model_and_the_others_the_default(chair_model):
    settings = Settings(features={"models": {"chair": chair_model, "stool": chair_model}})
    extractors = get_extractors(settings)
    chair = extractors.for_category("chair")
    assert isinstance(chair, LearnedExtractor) and chair.name == "learned-resunet-small"
    assert extractors.for_category("stool") is chair  # one file, one onnxruntime session
    assert extractors.default.name == "classical-fpfh"
    # Tables, and a category added later through POST /models, get the default backend.
    assert extractors.for_category("table") is extractors.default
    assert extractors.for_category("sofa") is extractors.default


def test_the_default_learned_model_is_shared_with_a_category_naming_the_same_file(chair_model):
    features = {"backend": "learned", "model_path": chair_model, "models": {"chair": chair_model}}
    extractors = get_extractors(Settings(features=features))
    assert extractors.for_category("chair") is extractors.default
    assert extractors.for_category("table").name == "learned-resunet-small"


def test_no_models_means_the_default_everywhere():
    extractors = get_extractors(Settings(features={"models": {}}))
    assert extractors.by_category == {}
    assert extractors.for_category("chair") is extractors.default


def test_a_model_trained_at_another_voxel_size_is_refused(chair_model):
    features = {"models": {"chair": chair_model}, "voxel_size": 0.05}
    with pytest.raises(ValueError, match="CORSAIR_FEATURES__VOXEL_SIZE=0.03"):
        get_extractors(Settings(features=features))


def test_a_missing_model_fails_at_start_up(tmp_path):
    missing = tmp_path / "chair.onnx"
    with pytest.raises(FileNotFoundError, match=f"no ONNX model at {missing}"):
        get_extractors(Settings(features={"models": {"chair": missing}}))


def test_blas_threads_are_capped_for_the_process():
    from threadpoolctl import threadpool_info, threadpool_limits

    from service.factories import limit_blas_threads

    def blas_threads():
        return {p["num_threads"] for p in threadpool_info() if p["user_api"] == "blas"}

    with threadpool_limits(limits=2, user_api="blas"):  # restores the process's, afterwards
        limit_blas_threads(Settings(features={"blas_threads": 1}))
        assert blas_threads() == {1}


def test_the_engine_runs_a_request_on_the_configured_threads():
    from service.factories import get_engine

    assert get_engine(Settings()).workers.threads == 2
    assert get_engine(Settings(limits={"request_threads": 1})).workers.threads == 1

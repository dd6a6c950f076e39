"""The learned (ONNX) feature backend: features in voxel order, refusals, the factory branch."""

import json

import numpy as np
import pytest

from model.shapes import generate
from service.errors import InvalidPointCloud
from service.factories import get_extractor
from service.features.base import MIN_VOXELS
from service.features.learned import LearnedExtractor, file_sha256, manifest_path, read_manifest
from service.pointcloud.voxels import voxel_downsample
from service.settings import Settings

VOXEL = 0.03


@pytest.fixture(scope="module")
def model_path(tmp_path_factory):
    """An untrained small encoder, exported once (export needs torch; serving does not)."""
    pytest.importorskip("torch")
    from model.encoder.export import export_random_init

    out = tmp_path_factory.mktemp("model") / "small.onnx"
    export_random_init(out, "resunet-small", VOXEL, out_channels=16, seed=1)
    return out


@pytest.fixture(scope="module")
def extractor(model_path):
    return LearnedExtractor(model_path)


def test_features_are_one_row_per_voxel_in_voxel_order(extractor):
    xyz = generate("chair", 2).sample(5000)
    f = extractor.extract(xyz)
    np.testing.assert_allclose(f.xyz, voxel_downsample(xyz, VOXEL), atol=1e-6)
    assert f.xyz.dtype == f.local.dtype == f.global_.dtype == np.float32
    assert f.local.shape == (len(f.xyz), 16) and f.global_.shape == (256,)
    np.testing.assert_allclose(np.linalg.norm(f.local, axis=1), 1.0, atol=1e-5)
    assert abs(np.linalg.norm(f.global_) - 1.0) < 1e-5
    shuffled = extractor.extract(xyz[np.random.default_rng(0).permutation(len(xyz))])
    np.testing.assert_allclose(shuffled.local, f.local, atol=1e-6)


def test_a_feature_moves_with_its_voxel(extractor):
    # A shift by 8 voxels (the coarsest stride) leaves every neighbourhood as it was, so row i
    # must still be voxel i's feature. Points at voxel centres: no rounding at voxel borders.
    centres = (np.unique(np.floor(generate("table", 1).sample(4000) / VOXEL), axis=0) + 0.5) * VOXEL
    shift = np.array([8, -16, 24]) * VOXEL
    a, b = extractor.extract(centres), extractor.extract(centres + shift)
    np.testing.assert_allclose(b.xyz, a.xyz + shift, atol=1e-5)
    np.testing.assert_allclose(b.local, a.local, atol=1e-5)
    np.testing.assert_allclose(b.global_, a.global_, atol=1e-5)


def test_too_few_voxels_and_absurd_extents_are_invalid_point_clouds(extractor):
    few = np.arange(3 * (MIN_VOXELS - 1), dtype=np.float32).reshape(-1, 3) * VOXEL
    with pytest.raises(InvalidPointCloud, match=f"at least {MIN_VOXELS}"):
        extractor.extract(few)
    huge = np.random.default_rng(0).uniform(-1e6, 1e6, size=(100, 3))
    with pytest.raises(InvalidPointCloud, match="wrong units"):
        extractor.extract(huge)


def test_describe_names_the_weights(extractor, model_path):
    d = extractor.describe()
    assert d["name"] == extractor.name == "learned-resunet-small"
    assert d["version"] == extractor.version == "untrained-" + file_sha256(model_path)[:12]
    assert (d["voxel_size"], d["local_dim"], d["global_dim"]) == (VOXEL, 16, 256)
    assert d["trained"] is False and d["training"] is None
    json.dumps(d)  # stored in the index metadata


def _fake_model(tmp_path, **changes):
    """A stand-in .onnx file and a manifest for it (read_manifest never parses the graph)."""
    onnx = tmp_path / "m.onnx"
    onnx.write_bytes(b"not really onnx")
    from service.features.learned import INPUT_NAMES, KERNEL, MANIFEST_FORMAT

    manifest = {
        "format": MANIFEST_FORMAT,
        "inputs": list(INPUT_NAMES),
        "outputs": ["local", "global"],
        "input_features": "ones",
        "kernel": KERNEL,
        "voxel_size": 0.03,
        "local_dim": 32,
        "global_dim": 256,
        "trained": True,
        "architecture": {"name": "resunet"},
        "onnx_sha256": file_sha256(onnx),
    } | changes
    manifest_path(onnx).write_text(json.dumps(manifest))
    return onnx


@pytest.mark.parametrize(
    "changes,message",
    [
        ({"format": "corsair-encoder-onnx/0"}, "format is"),
        ({"inputs": ["feats"]}, "inputs is"),
        ({"kernel": {"size": 5, "levels": 4}}, "kernel is"),
        ({"input_features": "normals"}, "input_features is"),
        ({"global_feature": "pca"}, "global_feature is"),
        ({"voxel_size": 0}, "voxel_size must be"),
        ({"trained": "yes"}, "needs 'trained'"),
        ({"onnx_sha256": "0" * 64}, "does not match the sha256"),
    ],
)
def test_a_manifest_it_cannot_serve_is_refused(tmp_path, changes, message):
    with pytest.raises(ValueError, match=message):
        read_manifest(_fake_model(tmp_path, **changes))


def test_a_valid_manifest_reads_and_a_missing_one_is_reported(tmp_path):
    onnx = _fake_model(tmp_path)
    assert read_manifest(onnx)["voxel_size"] == 0.03
    manifest_path(onnx).unlink()
    with pytest.raises(FileNotFoundError, match="no manifest"):
        LearnedExtractor(onnx)


def test_factory_builds_the_learned_backend_from_settings(model_path):
    features = {"backend": "learned", "model_path": model_path, "onnx_threads": 1}
    assert get_extractor(Settings(features=features)).name == "learned-resunet-small"
    with pytest.raises(ValueError, match="CORSAIR_FEATURES__VOXEL_SIZE=0.03"):
        get_extractor(Settings(features=features | {"voxel_size": 0.05}))
    with pytest.raises(ValueError, match="needs features.model_path"):
        get_extractor(Settings(features={"backend": "learned"}))


def test_a_model_with_invariant_inputs_is_served_with_them(tmp_path):
    pytest.importorskip("torch")
    from model.encoder.export import export_random_init

    out = tmp_path / "inv.onnx"
    export_random_init(out, "resunet-small", VOXEL, out_channels=16, input_features="invariant")
    extractor = LearnedExtractor(out)
    assert extractor.input_features == "invariant"
    f = extractor.extract(generate("table", 1).sample(3000))
    assert f.local.shape == (len(f.xyz), 16) and np.isfinite(f.local).all()
    # Its inputs' pieces (kernel maps, each radius) on two threads: the same features.
    two = LearnedExtractor(out, request_threads=2).extract(generate("table", 1).sample(3000))
    np.testing.assert_array_equal(two.local, f.local)
    np.testing.assert_array_equal(two.global_, f.global_)


def test_a_model_exported_with_the_shape_distribution_returns_it_as_global(tmp_path):
    pytest.importorskip("torch")
    from model.encoder.checkpoint import EncoderConfig, save_checkpoint
    from model.encoder.export import export_checkpoint
    from service.features.classical import SHAPE_DIM, shape_distribution

    config = EncoderConfig("resunet-small", 16, VOXEL, {"t": 1}, "invariant")
    save_checkpoint(tmp_path / "c.pt", config.build().eval(), config)
    manifest = export_checkpoint(tmp_path / "c.pt", tmp_path / "m.onnx", "shape-distribution")
    assert (manifest["global_feature"], manifest["global_dim"]) == ("shape-distribution", SHAPE_DIM)
    embedding = export_checkpoint(tmp_path / "c.pt", tmp_path / "e.onnx")
    sd, emb = LearnedExtractor(tmp_path / "m.onnx"), LearnedExtractor(tmp_path / "e.onnx")
    xyz = generate("chair", 3).sample(4000)
    f, g = sd.extract(xyz), emb.extract(xyz)
    np.testing.assert_array_equal(f.global_, shape_distribution(f.xyz))
    np.testing.assert_array_equal(f.local, g.local)  # the same graph; only the global differs
    assert g.global_.shape == (embedding["global_dim"],)
    # An index of one cannot be served by the other: their versions differ.
    assert sd.version == emb.version + "+shape-distribution"
    assert sd.describe()["global_feature"] == "shape-distribution"

"""The sparse ResUNet: sparse conv vs dense conv3d, BatchNorm folding, batching, torch vs
onnxruntime parity, checkpoints and the export command."""

import json

import numpy as np
import pytest

torch = pytest.importorskip("torch")
ort = pytest.importorskip("onnxruntime")
F = torch.nn.functional

from typer.testing import CliRunner  # noqa: E402

from model.encoder.checkpoint import EncoderConfig, load_checkpoint, save_checkpoint  # noqa: E402
from model.encoder.export import example_inputs, export_checkpoint, export_onnx  # noqa: E402
from model.encoder.resunet import ARCHITECTURES, get_model  # noqa: E402
from model.encoder.sparse import ConvBN, SparseConv, fold_batchnorm  # noqa: E402
from model.shapes import generate  # noqa: E402
from service.cli import command_line  # noqa: E402
from service.features.invariants import channels  # noqa: E402
from service.features.kernel_maps import MAP_NAMES, build_kernel_maps, voxelise  # noqa: E402
from service.features.learned import manifest_path  # noqa: E402

app = command_line()

GRID = 8  # dense reference grid, voxels per axis at the fine level


def _occupied(seed, n=60):
    """n distinct sorted voxels in [0, GRID)^3."""
    cells = np.random.default_rng(seed).choice(GRID**3, size=n, replace=False)
    return np.column_stack(np.unravel_index(np.sort(cells), (GRID,) * 3)).astype(np.int64)


def _dense(coords, feats, size):
    """(1, C, size, size, size) grid with feats at coords, zeros elsewhere."""
    grid = feats.new_zeros((1, feats.shape[1], size, size, size))
    grid[0, :, coords[:, 0], coords[:, 1], coords[:, 2]] = feats.T
    return grid


def _at(grid, coords):
    return grid[0, :, coords[:, 0], coords[:, 1], coords[:, 2]].T


@pytest.mark.parametrize("kind", ["sub", "down", "up"])
def test_sparse_conv_equals_dense_conv3d_and_so_do_its_gradients(kind):
    torch.manual_seed(0)
    km = build_kernel_maps(_occupied(0))
    fine, coarse = km.coords[0], km.coords[1]
    c_in, c_out = 3, 4
    conv = SparseConv(c_in, c_out, bias=True).double()
    if kind == "up":  # coarse level in, fine level out
        src, dst, kmap, size = coarse, fine, km.maps["up_s2_s1"], GRID // 2
        dense_w = conv.weight.permute(1, 2, 0).reshape(c_in, c_out, 3, 3, 3)
    else:
        src, dst = fine, fine if kind == "sub" else coarse
        kmap, size = km.maps["sub_s1" if kind == "sub" else "down_s1_s2"], GRID
        dense_w = conv.weight.permute(2, 1, 0).reshape(c_out, c_in, 3, 3, 3)
    feats = torch.randn(len(src), c_in, dtype=torch.float64, requires_grad=True)
    sparse = conv(feats, torch.from_numpy(kmap))
    grid = _dense(src, feats, size)
    if kind == "up":
        dense = F.conv_transpose3d(grid, dense_w, conv.bias, stride=2, padding=1, output_padding=1)
    else:
        dense = F.conv3d(grid, dense_w, conv.bias, stride=1 if kind == "sub" else 2, padding=1)
    dense = _at(dense, dst)
    torch.testing.assert_close(sparse, dense, rtol=1e-10, atol=1e-10)
    upstream = torch.randn_like(sparse)
    g_sparse = torch.autograd.grad(sparse, [feats, conv.weight, conv.bias], upstream)
    g_dense = torch.autograd.grad(dense, [feats, conv.weight, conv.bias], upstream)
    for a, b in zip(g_sparse, g_dense, strict=True):
        torch.testing.assert_close(a, b, rtol=1e-10, atol=1e-10)


def test_sparse_conv_passes_gradcheck():
    torch.manual_seed(0)
    km = build_kernel_maps(_occupied(1, n=20))
    conv = SparseConv(2, 3, bias=True).double()
    feats = torch.randn(20, 2, dtype=torch.float64, requires_grad=True)
    kmap = torch.from_numpy(km.maps["down_s1_s2"])

    def conv_of(f, w, b):
        return torch.func.functional_call(conv, {"weight": w, "bias": b}, (f, kmap))

    assert torch.autograd.gradcheck(conv_of, (feats, conv.weight, conv.bias))


def _randomise_norms(model):
    """BatchNorm statistics and affine parameters far from identity, so folding is tested."""
    g = torch.Generator().manual_seed(1)
    for m in model.modules():
        if isinstance(m, torch.nn.BatchNorm1d):
            n = m.num_features
            m.running_mean.copy_(0.2 * torch.randn(n, generator=g))
            m.running_var.copy_(0.5 + torch.rand(n, generator=g))
            m.weight.data.copy_(0.5 + torch.rand(n, generator=g))
            m.bias.data.copy_(0.1 * torch.randn(n, generator=g))
    return model.eval()


def test_folding_batchnorm_keeps_the_output():
    torch.manual_seed(0)
    layer = _randomise_norms(ConvBN(3, 5))
    kmap = torch.from_numpy(build_kernel_maps(_occupied(2)).maps["sub_s1"])
    feats = torch.randn(60, 3)
    before = layer(feats, kmap)
    fold_batchnorm(layer)
    assert isinstance(layer.norm, torch.nn.Identity)
    torch.testing.assert_close(layer(feats, kmap), before, rtol=1e-5, atol=1e-5)


def _inputs(xyz, voxel=0.03):
    return example_inputs(xyz, voxel)


def _run_torch(model, inputs):
    with torch.no_grad():
        local, global_ = model(inputs[0], dict(zip(MAP_NAMES, inputs[1:], strict=True)))
    return local.numpy(), global_.numpy()


def test_a_batch_of_clouds_gives_each_cloud_its_own_features():
    torch.manual_seed(0)
    model = _randomise_norms(get_model("resunet-small"))
    clouds = [generate("chair", 1).sample(1500), generate("table", 2).sample(1500)]
    alone = [_run_torch(model, _inputs(c)) for c in clouds]
    xyz = np.vstack(clouds)
    v = voxelise(xyz, 0.03, batch=np.repeat([0, 1], 1500))
    km = build_kernel_maps(v.coords, v.batch)
    maps = {k: torch.from_numpy(a) for k, a in km.maps.items()}
    batch_s8 = torch.from_numpy(km.batch[-1])
    with torch.no_grad():
        local, global_ = model(torch.ones(len(v.coords), 1), maps, batch_s8, num_clouds=2)
    n0 = int((v.batch == 0).sum())
    np.testing.assert_allclose(local[:n0].numpy(), alone[0][0], atol=1e-5)
    np.testing.assert_allclose(local[n0:].numpy(), alone[1][0], atol=1e-5)
    np.testing.assert_allclose(global_.numpy(), np.vstack([a[1] for a in alone]), atol=1e-5)


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    """The default architecture with non-trivial norms, exported: (torch model, ORT session)."""
    torch.manual_seed(0)
    model = _randomise_norms(get_model("resunet"))
    out = tmp_path_factory.mktemp("onnx") / "resunet.onnx"
    config = EncoderConfig(training={"recipe": "test"})
    manifest = export_onnx(model, config, out, {"source": "test"})
    return model, ort.InferenceSession(str(out), providers=["CPUExecutionProvider"]), manifest


def _clouds():
    """Several sizes, including one voxel everywhere and one voxel at s8 only."""
    rng = np.random.default_rng(0)
    block = (rng.choice(512, 40, replace=False)[:, None] // [64, 8, 1] % 8 + 0.5) * 0.03
    return {
        "one voxel": np.array([[0.01, 0.02, 0.01]]),
        "one voxel at s8": block,
        "500 points": generate("table", 4).sample(500),
        "5k points": generate("chair", 5).sample(5000),
        "20k points": generate("chair", 6).sample(20000) * 1.5,
    }


@pytest.mark.parametrize("name", list(_clouds()))
def test_onnxruntime_matches_torch(exported, name):
    model, session, _ = exported
    inputs = _inputs(_clouds()[name])
    if name == "one voxel at s8":
        assert len(inputs[4]) == 1 and len(inputs[0]) == 40  # sub_s8 rows, feats rows
    local, global_ = _run_torch(model, inputs)
    feeds = {n.name: t.numpy() for n, t in zip(session.get_inputs(), inputs, strict=True)}
    ort_local, ort_global = session.run(["local", "global"], feeds)
    assert ort_local.shape == (len(inputs[0]), 32) and ort_global.shape == (1, 256)
    assert np.abs(ort_local - local).max() <= 1e-4
    assert np.abs(ort_global - global_).max() <= 1e-4
    np.testing.assert_allclose(np.linalg.norm(ort_local, axis=1), 1.0, atol=1e-5)


def test_manifest_describes_the_graph(exported):
    _, session, manifest = exported
    assert [i.name for i in session.get_inputs()] == manifest["inputs"]
    assert [o.name for o in session.get_outputs()] == manifest["outputs"] == ["local", "global"]
    arch = manifest["architecture"]
    assert arch["name"] == "resunet" and arch["parameters"] == 9_271_744
    assert manifest["trained"] is True and manifest["training"] == {"recipe": "test"}
    assert (manifest["voxel_size"], manifest["local_dim"], manifest["global_dim"]) == (
        0.03,
        32,
        256,
    )


def test_checkpoint_round_trip_and_export(tmp_path):
    torch.manual_seed(3)
    model = _randomise_norms(get_model("resunet-small", out_channels=16))
    config = EncoderConfig("resunet-small", 16, 0.05, training={"epochs": 1})
    save_checkpoint(tmp_path / "c.pt", model, config, extra={"epoch": 1})
    loaded, loaded_config, extra = load_checkpoint(tmp_path / "c.pt")
    assert loaded_config == config and extra == {"epoch": 1}
    inputs = _inputs(generate("chair", 0).sample(1000), 0.05)
    for a, b in zip(_run_torch(loaded, inputs), _run_torch(model, inputs), strict=True):
        np.testing.assert_array_equal(a, b)
    manifest = export_checkpoint(tmp_path / "c.pt", tmp_path / "c.onnx")
    assert (
        manifest["weights"]["source"] == "checkpoint" and len(manifest["weights"]["sha256"]) == 64
    )
    assert (manifest["voxel_size"], manifest["local_dim"]) == (0.05, 16)
    with pytest.raises(ValueError, match="does not match"):
        save_checkpoint(tmp_path / "d.pt", model, EncoderConfig("resunet", 16))


def test_export_command_labels_a_random_init_untrained(tmp_path):
    out = tmp_path / "artifacts" / "untrained.onnx"
    args = ["export", "--random-init", "--architecture", "resunet-small", "--out", str(out)]
    r = CliRunner().invoke(app, args)
    assert r.exit_code == 0, r.output
    assert "UNTRAINED" in r.output
    manifest = json.loads(manifest_path(out).read_text())
    assert manifest["trained"] is False and manifest["training"] is None
    assert manifest["weights"] == {"source": "random-init", "seed": 0, "sha256": None}
    r = CliRunner().invoke(app, ["export", "--out", str(out)])
    assert r.exit_code == 1 and "exactly one of" in r.output


def test_every_architecture_has_a_unique_name():
    assert all(name == cls.NAME for name, cls in ARCHITECTURES.items())
    with pytest.raises(ValueError, match="unknown architecture"):
        get_model("pointnet")


def test_invariant_inputs_export_with_their_kind_and_onnx_matches_torch(tmp_path):
    torch.manual_seed(4)
    config = EncoderConfig("resunet-small", 16, 0.03, training={"t": 1}, input_features="invariant")
    model = _randomise_norms(config.build())
    assert model.describe()["in_channels"] == channels("invariant")
    save_checkpoint(tmp_path / "c.pt", model, config)
    manifest = export_checkpoint(tmp_path / "c.pt", tmp_path / "c.onnx")
    assert manifest["input_features"] == "invariant"
    inputs = example_inputs(generate("chair", 7).sample(5000), 0.03, "invariant")
    assert inputs[0].shape == (len(inputs[1]), channels("invariant"))
    local, global_ = _run_torch(model, inputs)
    session = ort.InferenceSession(str(tmp_path / "c.onnx"), providers=["CPUExecutionProvider"])
    feeds = {n.name: t.numpy() for n, t in zip(session.get_inputs(), inputs, strict=True)}
    ort_local, ort_global = session.run(["local", "global"], feeds)
    assert np.abs(ort_local - local).max() <= 1e-4
    assert np.abs(ort_global - global_).max() <= 1e-4

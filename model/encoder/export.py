"""Export an encoder for the service: NAME.onnx and NAME.manifest.json beside it.

The graph takes the voxel features and the kernel maps (dynamic voxel counts) and returns the
local and global features; BatchNorm is folded into the convolutions first. The manifest says
everything service/features/learned.py checks before serving: voxel size, dims, opset, input
and output names, architecture, training recipe, and the sha256 of the .onnx (the weights).
"""

from __future__ import annotations

import copy
import json
import logging
import warnings
from pathlib import Path

import numpy as np
import torch
from torch import nn

from model.encoder.checkpoint import EncoderConfig, load_checkpoint
from model.encoder.resunet import ResUNet
from model.encoder.sparse import fold_batchnorm
from service.features.classical import SHAPE_DIM
from service.features.invariants import input_features
from service.features.kernel_maps import MAP_NAMES, build_kernel_maps, voxelise
from service.features.learned import (
    GLOBAL_FEATURES,
    INPUT_NAMES,
    KERNEL,
    MANIFEST_FORMAT,
    OUTPUT_NAMES,
    file_sha256,
    manifest_path,
)

log = logging.getLogger(__name__)

OPSET = 17


class _Graph(nn.Module):
    """The exported signature: positional tensors, in INPUT_NAMES order, one cloud."""

    def __init__(self, net: ResUNet):
        super().__init__()
        self.net = net

    def forward(self, feats: torch.Tensor, *maps: torch.Tensor):
        return self.net(feats, dict(zip(MAP_NAMES, maps, strict=True)))


def example_inputs(
    xyz: np.ndarray, voxel_size: float, kind: str = "ones"
) -> tuple[torch.Tensor, ...]:
    """The graph's inputs for one cloud xyz (N, 3): feats, then the maps in MAP_NAMES order."""
    voxels = voxelise(xyz, voxel_size)
    maps = build_kernel_maps(voxels.coords)
    feats = torch.from_numpy(input_features(kind, voxels.means, voxel_size))
    return (feats, *(torch.from_numpy(maps.maps[name]) for name in MAP_NAMES))


def _dynamic_axes() -> dict[str, dict[int, str]]:
    # A map has one row per output voxel: its last "_sN" names the output level.
    axes = {name: {0: "n_" + name.split("_")[-1]} for name in MAP_NAMES}
    return {"feats": {0: "n_s1"}, **axes, "local": {0: "n_s1"}}


def export_onnx(
    model: ResUNet,
    config: EncoderConfig,
    out: str | Path,
    weights: dict,
    global_feature: str = "embedding",
) -> dict:
    """Write out (.onnx) and its manifest; weights says where the weights came from;
    global_feature is what the service returns as the global feature (learned.py)."""
    if global_feature not in GLOBAL_FEATURES:
        raise ValueError(f"global_feature must be one of {GLOBAL_FEATURES}; got {global_feature!r}")
    from model.shapes import generate

    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    net = fold_batchnorm(copy.deepcopy(model))
    # Trace on a real shape: every level has several voxels, so no size-1 dim gets baked in.
    inputs = example_inputs(
        generate("chair", 0).sample(2000), config.voxel_size, config.input_features
    )
    # The TorchScript exporter is deprecated in favour of dynamo, which needs onnxscript and
    # gains nothing for this static graph; silence its warning rather than every caller's logs.
    with torch.no_grad(), warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)
        torch.onnx.export(
            _Graph(net),
            inputs,
            str(out),
            input_names=list(INPUT_NAMES),
            output_names=list(OUTPUT_NAMES),
            dynamic_axes=_dynamic_axes(),
            opset_version=OPSET,
            dynamo=False,  # the dynamo exporter needs onnxscript; this one is enough here
            do_constant_folding=True,
        )
    manifest = {
        "format": MANIFEST_FORMAT,
        "architecture": model.describe(),
        "voxel_size": config.voxel_size,
        "local_dim": model.out_channels,
        "global_dim": model.global_dim if global_feature == "embedding" else SHAPE_DIM,
        "global_feature": global_feature,
        "input_features": config.input_features,
        "kernel": KERNEL,
        "opset": OPSET,
        "inputs": list(INPUT_NAMES),
        "outputs": list(OUTPUT_NAMES),
        "trained": config.training is not None,
        "training": config.training,
        "weights": weights,
        "onnx_sha256": file_sha256(out),
        "exported_with": {"torch": torch.__version__},
    }
    manifest_path(out).write_text(json.dumps(manifest, indent=2) + "\n")
    log.info("wrote %s and %s", out, manifest_path(out))
    return manifest


def export_checkpoint(
    checkpoint: str | Path, out: str | Path, global_feature: str = "embedding"
) -> dict:
    """Export a trained checkpoint (model/encoder/checkpoint.py)."""
    model, config, _ = load_checkpoint(checkpoint)
    weights = {"source": "checkpoint", "file": Path(checkpoint).name}
    weights |= {"sha256": file_sha256(checkpoint)}
    return export_onnx(model, config, out, weights, global_feature)


def export_random_init(
    out: str | Path,
    architecture: str = "resunet",
    voxel_size: float = 0.03,
    out_channels: int = 32,
    seed: int = 0,
    input_features: str = "ones",
) -> dict:
    """Export an UNTRAINED model (manifest: trained false), to exercise the serving path."""
    torch.manual_seed(seed)
    config = EncoderConfig(architecture, out_channels, voxel_size, None, input_features)
    weights = {"source": "random-init", "seed": seed, "sha256": None}
    return export_onnx(config.build().eval(), config, out, weights)

"""The learned feature backend: the CORSAIR encoder, exported to ONNX, run by onnxruntime on CPU.

No torch here: `corsair export` (model/encoder/export.py) writes NAME.onnx and the manifest
NAME.manifest.json beside it; this module checks the manifest and serves the model. Voxelisation
and kernel maps are numpy (kernel_maps.py); the graph holds only the network.
"""

from __future__ import annotations

import hashlib
import json
import logging
from functools import partial
from pathlib import Path

import numpy as np

from service.errors import InvalidPointCloud
from service.features.base import MIN_VOXELS, Features
from service.features.classical import shape_distribution
from service.features.invariants import KINDS as INPUT_KINDS
from service.features.invariants import input_feature_parts
from service.features.kernel_maps import (
    LEVELS,
    MAP_NAMES,
    GridTooLarge,
    build_kernel_maps,
    voxelise,
)
from service.workers import Workers

log = logging.getLogger(__name__)

MANIFEST_FORMAT = "corsair-encoder-onnx/1"
INPUT_NAMES = ("feats", *MAP_NAMES)
OUTPUT_NAMES = ("local", "global")
# Where Features.global_ comes from: the graph's embedding head (the paper's g^X), or the
# classical rotation-invariant shape distribution of the voxel means (classical.py), for
# models whose embedding head does not retrieve better than it yet (model/README.md).
GLOBAL_FEATURES = ("embedding", "shape-distribution")
# What this module's kernel maps provide; a model that needs other maps cannot be served.
KERNEL = {"size": 3, "levels": LEVELS}


def manifest_path(onnx_path: str | Path) -> Path:
    """NAME.manifest.json beside NAME.onnx."""
    path = Path(onnx_path)
    return path.with_name(path.stem + ".manifest.json")


def file_sha256(path: str | Path) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def read_manifest(onnx_path: str | Path) -> dict:
    """The manifest of onnx_path, checked; ValueError says why a model cannot be served."""
    onnx_path, path = Path(onnx_path), manifest_path(onnx_path)
    if not onnx_path.is_file():
        raise FileNotFoundError(f"no ONNX model at {onnx_path}")
    if not path.is_file():
        raise FileNotFoundError(f"no manifest {path} beside {onnx_path} (write both with export)")
    manifest = json.loads(path.read_text())
    expected = {
        "format": MANIFEST_FORMAT,
        "inputs": list(INPUT_NAMES),
        "outputs": list(OUTPUT_NAMES),
        "kernel": KERNEL,
    }
    for key, value in expected.items():
        if manifest.get(key) != value:
            raise ValueError(
                f"{path}: {key} is {manifest.get(key)!r}, but this service serves {value!r}; "
                "re-export the model with this version of corsair"
            )
    if manifest.get("input_features") not in INPUT_KINDS:
        raise ValueError(
            f"{path}: input_features is {manifest.get('input_features')!r}, but this service "
            f"computes only {', '.join(INPUT_KINDS)}; re-export the model with this corsair"
        )
    if manifest.setdefault("global_feature", "embedding") not in GLOBAL_FEATURES:
        raise ValueError(
            f"{path}: global_feature is {manifest['global_feature']!r}; this service computes "
            f"{', '.join(GLOBAL_FEATURES)}"
        )
    for key in ("voxel_size", "local_dim", "global_dim"):
        if not isinstance(manifest.get(key), (int, float)) or manifest[key] <= 0:
            raise ValueError(f"{path}: {key} must be a positive number; got {manifest.get(key)!r}")
    arch = manifest.get("architecture")
    if (
        not isinstance(manifest.get("trained"), bool)
        or not isinstance(arch, dict)
        or not arch.get("name")
    ):
        raise ValueError(f"{path}: needs 'trained' (true/false) and 'architecture' with a name")
    if file_sha256(onnx_path) != manifest.get("onnx_sha256"):
        raise ValueError(f"{onnx_path} does not match the sha256 in {path}: mixed-up artifacts?")
    return manifest


class LearnedExtractor:
    """Local and global features of the exported encoder; thread-safe (one shared session).

    Features.xyz are the voxel means at the manifest's voxel size, in sorted-key order
    (kernel_maps.py), and row i of Features.local belongs to xyz[i].
    """

    def __init__(
        self,
        model_path: str | Path,
        *,
        intra_op_threads: int = 2,
        inter_op_threads: int = 1,
        request_threads: int = 1,
    ):
        """request_threads: the threads the inputs' independent pieces run on (the kernel maps
        and each radius's invariant features; workers.py), besides onnxruntime's own."""
        import onnxruntime as ort

        self._workers = Workers.shared(request_threads)

        self.model_path = Path(model_path)
        self.manifest = read_manifest(self.model_path)
        options = ort.SessionOptions()
        # Defaults for the 2-core target: both cores on each matmul, no parallel branches.
        options.intra_op_num_threads = intra_op_threads
        options.inter_op_num_threads = inter_op_threads
        options.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
        # No spin-waiting after a run: RANSAC and the web server need those cores next.
        options.add_session_config_entry("session.intra_op.allow_spinning", "0")
        self._session = ort.InferenceSession(
            str(self.model_path), options, providers=["CPUExecutionProvider"]
        )
        graph_inputs = tuple(i.name for i in self._session.get_inputs())
        if set(graph_inputs) != set(INPUT_NAMES):
            raise ValueError(
                f"{self.model_path}: graph inputs {graph_inputs} are not {INPUT_NAMES}"
            )
        m = self.manifest
        self.name = f"learned-{m['architecture']['name']}"
        # The weights' hash is the version: an index built by other weights is refused.
        self.version = ("" if m["trained"] else "untrained-") + m["onnx_sha256"][:12]
        self.voxel_size = float(m["voxel_size"])
        self.input_features = m["input_features"]
        self.global_feature = m["global_feature"]
        if self.global_feature != "embedding":  # another global feature: another index
            self.version += "+" + self.global_feature
        if not m["trained"]:
            log.warning("%s holds an UNTRAINED encoder: its features are meaningless", model_path)

    def extract(self, xyz: np.ndarray) -> Features:
        try:
            voxels = voxelise(xyz, self.voxel_size)
        except GridTooLarge as exc:
            raise InvalidPointCloud(f"{exc} of size {self.voxel_size}: wrong units?") from None
        if len(voxels.coords) < MIN_VOXELS:
            raise InvalidPointCloud(
                f"points occupy only {len(voxels.coords)} voxels of size {self.voxel_size}; at "
                f"least {MIN_VOXELS} are needed (is the cloud in the CAD models' units?)"
            )
        # The kernel maps and the input features at once, the longest pieces first.
        tasks, join = input_feature_parts(self.input_features, voxels.means, self.voxel_size)
        *done, maps = self._workers.run([*tasks, partial(build_kernel_maps, voxels.coords)])
        feats = join(done)
        local, global_ = self._session.run(OUTPUT_NAMES, {"feats": feats, **maps.maps})
        if self.global_feature == "shape-distribution":
            return Features(voxels.means, local, shape_distribution(voxels.means))
        return Features(voxels.means, local, global_[0])

    def describe(self) -> dict:
        m = self.manifest
        return {
            "name": self.name,
            "version": self.version,
            "voxel_size": self.voxel_size,
            "local_dim": m["local_dim"],
            "global_dim": m["global_dim"],
            "global_feature": self.global_feature,
            "input_features": self.input_features,
            "architecture": m["architecture"],
            "trained": m["trained"],
            "training": m["training"],
            "onnx_sha256": m["onnx_sha256"],
        }

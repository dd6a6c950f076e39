"""TrainConfig: every knob of a training run, with the paper's values as defaults.

Units. Shapes are in normalised canonical coordinates (NCC): category-canonical pose (y up),
bounding box centred at the origin, bounding-box diagonal 1 (model/shapes and ShapeNet PC15k
after centring). Local radii are in voxels (voxel_size input units). The Chamfer distance is
the authors' code's definition, not the paper's formula: the MEAN nearest-neighbour distance
(not squared) from X to Y plus that from Y to X (chamfer.py). The authors compute it on clouds
centred at their mean and scaled to a maximum radius of 1; on PC15k that radius is 0.51
bounding-box diagonals (mean over the 140 shapes, std 0.05), so their delta+ = 0.15 and
delta- = 0.20 become 0.15 * 0.51 = 0.077 and 0.20 * 0.51 = 0.102 here.

A config file (JSON or YAML) holds any subset of these fields; the rest keep their defaults.
Checkpoints embed the full config (model_dump), so a run resumes and exports with its recipe.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, model_validator

# ShapeNet PC15k beside the checkout (../shared/data/shapenet_pc15k), as service/eval uses it.
SHARED_PC15K = Path(__file__).resolve().parents[3] / "shared" / "data" / "shapenet_pc15k"
SYNSETS = {"chair": "03001627", "table": "04379243"}


class _Section(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class DataConfig(_Section):
    """Training shapes: generated ones plus, when real_path has the category, real ones; or,
    with `source`, the shape files of one folder (any category, model/train/source.py)."""

    real_path: str | None = Field(
        "auto", description="PC15k folder (synset sub-folders); 'auto' = ../shared when present"
    )
    val_per_category: int = Field(20, ge=1, description="last N real shapes by file name")
    final_fit: bool = Field(
        False,
        description="train on the held-out real shapes too (the last step once a recipe is "
        "chosen): validation still runs on them, but they are no longer unseen",
    )
    source: str | None = Field(
        None, description="a folder of one category's shape files; replaces real_path"
    )
    holdout: float = Field(
        0.2, gt=0, lt=1, description="with source: the last fraction by file name is held out"
    )
    min_holdout: int = Field(3, ge=1, description="with source: at least this many held out")
    mesh_points: int = Field(15_000, ge=100, description="with source: points per mesh (PC15k's)")
    generated: int = Field(1000, ge=0, description="generated shapes, seeds generated_seed...")
    generated_seed: int = 0
    val_generated_seed: int = Field(
        1_000_000, description="held-out generated shapes when there are no real ones"
    )
    real_weight: float = Field(0.5, ge=0, le=1, description="chance an anchor is a real shape")
    points: int = Field(5000, ge=100, description="points per training cloud before density aug")
    chamfer_points: int = Field(2048, ge=16, description="points per cloud for the matrix D")
    chamfer_queries: int = Field(128, ge=1, description="of those, the queries of each SCD")
    cache_dir: str = ".cache/train/chamfer"


class AugmentConfig(_Section):
    """Applied independently to Y, P and N; all lengths in NCC units (diagonal 1)."""

    rotate: bool = True  # uniform SO(3)
    translation: float = Field(0.5, ge=0, description="uniform in [-t, t] per axis")
    partial_prob: float = Field(0.5, ge=0, le=1, description="hidden-point removal view")
    view_elevation_deg: tuple[float, float] = (-15.0, 75.0)
    view_distance: float = Field(2.0, gt=0, description="camera distance, in diagonals")
    min_visible: float = Field(0.15, gt=0, le=1, description="a view showing less is redrawn")
    noise_max: float = Field(0.005, ge=0, description="Gaussian std drawn in [0, noise_max]")
    density_min: float = Field(0.3, gt=0, le=1, description="keep a fraction in [min, 1]")
    density_gradient: float = Field(0.7, ge=0, lt=1, description="max linear density ramp")


class PairsConfig(_Section):
    """P_G / N_G from D (Sec. IV-B) and local point pairs in NCC (Sec. IV-A)."""

    tau_pos: float = Field(0.1, gt=0, le=1, description="P_G: rank <= tau+ |Y|")
    tau_neg: float = Field(0.5, gt=0, le=1, description="N_G: rank >= tau- |Y|")
    delta_pos: float = Field(0.077, gt=0, description="P_G: d_CD <= delta+ (mean-distance CD)")
    delta_neg: float = Field(0.102, ge=0, description="N_G: d_CD >= delta- (mean-distance CD)")
    positive_radius: float = Field(1.0, gt=0, description="tau, voxels, NCC")
    negative_radius: float = Field(3.0, gt=0, description="negatives at least this far, voxels")
    max_positive_pairs: int = Field(1024, ge=1, description="sampled per (Y, P)")
    min_matched: float = Field(
        0.05, ge=0, le=1, description="redraw P when fewer Y voxels than this have a positive"
    )
    draws: int = Field(5, ge=1, description="tries to find such a P")
    symmetric_negatives: bool = Field(
        True, description="no negative at a symmetric image of its anchor (pairs.py)"
    )
    self_positive: float = Field(
        0.0, ge=0, le=1, description="chance P is Y's own shape (FCGF's pairs; paper: 0)"
    )


class LossConfig(_Section):
    p_pos: float = Field(0.1, ge=0, description="contrastive positive threshold p+")
    p_neg: float = Field(1.5, gt=0, description="contrastive negative threshold p-")
    hardest_negative: bool = Field(True, description="FCGF's hardest-negative mining")
    hardest_candidates: int = Field(512, ge=1, description="candidate voxels per side")
    negative_weight: float = Field(1.0, ge=0)
    triplet_margin: float = Field(1.0, gt=0)
    triplet_weight: float = Field(1.0, ge=0, description="0 = local features only")


class OptimConfig(_Section):
    lr: float = Field(1e-3, gt=0)
    weight_decay: float = Field(1e-4, ge=0)
    lr_gamma_per_1000: float = Field(0.9, gt=0, le=1, description="exponential decay")
    grad_clip: float | None = Field(10.0, gt=0)


class ValConfig(_Section):
    every: int = Field(500, ge=1, description="steps between validations")
    seed: int = 12345
    match_radius: float = Field(2.0, gt=0, description="a feature match within this, voxels")
    inlier_ratio: float = Field(0.05, gt=0, le=1, description="FMR: pairs above this ratio")
    top_fraction: float = Field(0.1, gt=0, le=1, description="partner + retrieval M fraction")
    max_pairs: int = Field(20, ge=1, description="validation shapes used, at most")
    fpfh_baseline: bool = Field(True, description="score FPFH on the same pairs, once per run")
    best_metric: Literal["inlier_ratio", "precision_at_m"] = Field(
        "inlier_ratio", description="what best.pt maximises"
    )


class TrainConfig(_Section):
    category: str = Field(
        "chair",
        pattern=r"^[A-Za-z0-9][A-Za-z0-9._-]{0,127}$",  # a category name of the index
        description="chair or table; any name with data.source and no generated shapes",
    )
    init_from: str | None = Field(
        None, description="checkpoint whose weights start a fresh run (e.g. the local stage)"
    )
    train: Literal["all", "embedding"] = Field(
        "all", description="'embedding': the encoder is frozen and only the triplet loss trains"
    )
    architecture: str = "resunet-small"
    out_channels: int = Field(32, ge=1)
    voxel_size: float = Field(0.03, gt=0)
    input_features: Literal["ones", "invariant"] = Field(
        "invariant", description="per-voxel input: FCGF's constant or invariant geometry"
    )
    seed: int = 0
    steps: int = Field(20_000, ge=1)
    batch: int = Field(2, ge=1, description="(Y, P, N) triplets per step")
    log_every: int = Field(10, ge=1)
    checkpoint_every: int = Field(250, ge=1)
    keep_checkpoints: int = Field(3, ge=1)
    threads: int | None = Field(
        None, ge=1, description="torch intra-op threads (None: torch's default, one per core)"
    )
    data_workers: int = Field(
        0, ge=0, description="processes drawing the next steps' triplets while the network trains"
    )
    data: DataConfig = DataConfig()
    augment: AugmentConfig = AugmentConfig()
    pairs: PairsConfig = PairsConfig()
    loss: LossConfig = LossConfig()
    optim: OptimConfig = OptimConfig()
    val: ValConfig = ValConfig()

    @model_validator(mode="after")
    def _known_category(self) -> TrainConfig:
        """Only chairs and tables have PC15k folders and generated shapes (model/shapes)."""
        if self.category in SYNSETS:
            return self
        if self.data.source is None:
            raise ValueError(
                f"category {self.category!r} has no PC15k folder: give data.source (--source DIR)"
            )
        if self.data.generated:
            raise ValueError(f"no generated {self.category} shapes: set data.generated to 0")
        return self

    def real_folder(self) -> Path | None:
        """The category's PC15k folder, or None (generated shapes only, or data.source's)."""
        root = self.data.real_path
        if root is None or self.data.source is not None:
            return None
        base = SHARED_PC15K if root == "auto" else Path(root)
        folder = base / SYNSETS[self.category]
        if root != "auto" and not folder.is_dir():
            raise FileNotFoundError(f"no {self.category} folder {folder} in data {root}")
        return folder if folder.is_dir() else None


def read_config_file(path: str | Path) -> dict:
    """The fields set by a JSON or YAML config file, unvalidated."""
    path = Path(path)
    text = path.read_text()
    if path.suffix in (".yaml", ".yml"):
        try:
            import yaml
        except ImportError:
            raise ValueError("YAML configs need pyyaml (pip install pyyaml)") from None
        values = yaml.safe_load(text) or {}
    else:
        values = json.loads(text)
    if not isinstance(values, dict):
        raise ValueError(f"{path}: a config is a mapping of fields, got {type(values)}")
    return values


def load_config(path: str | Path | None, **overrides) -> TrainConfig:
    """A TrainConfig from a JSON or YAML file (None: defaults), top-level fields overridden."""
    values = {} if path is None else read_config_file(path)
    values.update({k: v for k, v in overrides.items() if v is not None})
    return TrainConfig.model_validate(values)

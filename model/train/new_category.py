"""A new category in a fixed time: `corsair train --category NAME --source DIR --minutes 30`.

One command reads a folder of the category's shapes (source.py), trains the encoder against a
wall-clock budget (plan.Budget) and exports it with BatchNorm folded, as `corsair export` does,
to OUT/NAME.onnx and its manifest. The budget covers all of it, reading to export.

The recipe is the shipped encoders' (model/recipes/local-stage.json: local features only,
a third of the pairs on the same shape) with what a budget on 2 shared cores needs, measured
there (model/README.md, "A new category in 30 minutes"): one torch thread, because with two
threads a step took 2-9x longer on a machine that other jobs kept busy, and one process that
draws the next step's triplets meanwhile. The global feature is the classical shape
distribution, as the shipped models', since the local stage does not train the embedding head.
"""

from __future__ import annotations

import json
import shlex
from dataclasses import dataclass
from pathlib import Path

from model.train.config import TrainConfig, load_config, read_config_file
from model.train.loop import train
from model.train.plan import Budget

GLOBAL_FEATURE = "shape-distribution"
# Overrides of the TrainConfig defaults for a budgeted run; a --config file overrides these.
RECIPE: dict = {
    "pairs": {"self_positive": 0.3},
    "loss": {"triplet_weight": 0.0},
    "threads": 1,
    "data_workers": 1,
    "log_every": 25,
    "checkpoint_every": 250,
}


@dataclass(frozen=True)
class NewCategory:
    """What the command made: the exported model, the checkpoint it came from, its split."""

    category: str
    onnx: Path
    checkpoint: Path
    step: int
    manifest: dict
    split: dict  # source.SourceSplit.summary(), or the PC15k split's validation ids
    wall_s: float


def budget_config(
    category: str | None, source: Path | None, config: Path | None = None, **overrides
) -> TrainConfig:
    """RECIPE under the file `config`, then the category and, with source, its folder alone
    (no generated shapes: model/shapes has chairs and tables only)."""
    if source is not None and category is None:
        raise ValueError("--source needs --category NAME: the name the service will know it by")
    values = _merge(RECIPE, read_config_file(config) if config is not None else {})
    if category is not None:
        values["category"] = category
    if source is not None:
        values["data"] = _merge(values.get("data", {}), {"source": str(source), "generated": 0})
    return load_config(None, **_merge(values, overrides))


def train_budgeted(config: TrainConfig, out: str | Path, budget: Budget) -> NewCategory:
    """Train within the budget, then export OUT/<category>.onnx from the last checkpoint (not
    best.pt: that one is chosen on the held-out shapes, which would then not be held out)."""
    from model.encoder.export import export_checkpoint

    out = Path(out)
    result = train(config, out, budget=budget)
    onnx = out / f"{config.category}.onnx"
    manifest = export_checkpoint(result.checkpoint, onnx, GLOBAL_FEATURE)
    summary = manifest["training"]["data"]
    split = summary.get("source") or {"held_out": summary["validation_queries"]}
    wall = budget.elapsed()
    return NewCategory(config.category, onnx, result.checkpoint, result.step, manifest, split, wall)


def how_to_serve(category: str, onnx: Path, source: Path | None) -> str:
    """Shell lines that index the category with the new model and serve it, the shipped
    encoders kept (CORSAIR_FEATURES__MODELS replaces their default when set)."""
    from service.settings import shipped_models

    models = {name: str(path) for name, path in shipped_models().items()}
    models[category] = str(onnx.resolve())
    env = f"CORSAIR_FEATURES__MODELS={shlex.quote(json.dumps(models))}"
    folder = shlex.quote(str(source)) if source is not None else "DIR"
    return "\n".join(
        [
            f"# serve {category} with {onnx} (the shipped encoders kept):",
            f"export {env}",
            f"corsair index build --category {category} --source {folder} --out INDEX",
            "corsair serve --index INDEX",
        ]
    )


def _merge(base: dict, top: dict) -> dict:
    """base with top's values, section by section."""
    merged = dict(base)
    for key, value in top.items():
        if isinstance(value, dict) and isinstance(merged.get(key), dict):
            merged[key] = _merge(merged[key], value)
        else:
            merged[key] = value
    return merged

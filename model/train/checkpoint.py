"""Training checkpoints: encoder checkpoints (model/encoder/checkpoint.py) whose extra holds
the training state, so `corsair export --checkpoint` reads them as they are.

OUT/checkpoints/step-NNNNNNN.pt every checkpoint_every steps (the last keep_checkpoints kept),
OUT/best.pt at the best validation inlier ratio. EncoderConfig.training is the recipe (the
full TrainConfig, data, step, last validation); extra holds the optimiser, the step, the torch
RNG state and the metrics history. Writes go through a temporary file and a rename.
"""

from __future__ import annotations

import shutil
from pathlib import Path

import torch

from model.encoder.checkpoint import EncoderConfig, load_checkpoint, save_checkpoint
from model.encoder.resunet import ResUNet
from model.train.config import TrainConfig


def checkpoint_dir(out: str | Path) -> Path:
    return Path(out) / "checkpoints"


def latest_checkpoint(out: str | Path) -> Path | None:
    """The checkpoint of the highest step in OUT, None when there is none."""
    found = sorted(checkpoint_dir(out).glob("step-*.pt"))
    return found[-1] if found else None


def encoder_config(config: TrainConfig, recipe: dict) -> EncoderConfig:
    return EncoderConfig(
        config.architecture, config.out_channels, config.voxel_size, recipe, config.input_features
    )


def save_state(
    out: str | Path,
    model: ResUNet,
    optimizer: torch.optim.Optimizer,
    config: TrainConfig,
    recipe: dict,
    state: dict,
    keep: int,
) -> Path:
    """Write OUT/checkpoints/step-<state['step']>.pt and drop all but the last `keep`."""
    path = checkpoint_dir(out) / f"step-{state['step']:07d}.pt"
    tmp = path.with_suffix(".tmp")
    extra = {
        "train_config": config.model_dump(mode="json"),
        "optimizer": optimizer.state_dict(),
        "torch_rng": torch.get_rng_state(),
        **state,
    }
    save_checkpoint(tmp, model, encoder_config(config, recipe), extra)
    tmp.replace(path)
    for old in sorted(checkpoint_dir(out).glob("step-*.pt"))[:-keep]:
        old.unlink()
    return path


def mark_best(out: str | Path, path: Path) -> Path:
    best = Path(out) / "best.pt"
    tmp = best.with_suffix(".tmp")
    shutil.copyfile(path, tmp)
    tmp.replace(best)
    return best


def load_state(path: str | Path) -> tuple[ResUNet, TrainConfig, dict]:
    """(model in train mode, its TrainConfig, extra) of a training checkpoint."""
    model, _, extra = load_checkpoint(path)
    if "train_config" not in extra:
        raise ValueError(f"{path} is an encoder checkpoint without training state")
    return model.train(), TrainConfig.model_validate(extra["train_config"]), extra

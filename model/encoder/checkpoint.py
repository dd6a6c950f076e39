"""Encoder checkpoints that carry their config: a checkpoint alone rebuilds its model."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from pathlib import Path

import torch

from model.encoder.resunet import ResUNet, get_model
from service.features.invariants import channels

FORMAT = "corsair-encoder-checkpoint/1"


@dataclass(frozen=True)
class EncoderConfig:
    """What defines a trained encoder besides its weights.

    voxel_size is in input units (the paper's 0.03 for unit-scale objects); training is the
    recipe that produced the weights (data, losses, epochs, seed), None for an untrained model;
    input_features names the per-voxel input (service/features/invariants.py KINDS).
    """

    architecture: str = "resunet"
    out_channels: int = 32
    voxel_size: float = 0.03
    training: dict | None = None
    input_features: str = "ones"

    def build(self) -> ResUNet:
        return get_model(self.architecture, self.out_channels, channels(self.input_features))


def save_checkpoint(
    path: str | Path, model: ResUNet, config: EncoderConfig, extra: dict | None = None
) -> None:
    """Write model's weights with config; extra holds anything else (optimiser state, epoch)."""
    if (model.NAME, model.out_channels) != (config.architecture, config.out_channels):
        raise ValueError(f"model {model.NAME}/{model.out_channels} does not match config {config}")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    payload = {
        "format": FORMAT,
        "config": dataclasses.asdict(config),
        "state_dict": model.state_dict(),
        "extra": extra or {},
    }
    torch.save(payload, path)


def load_checkpoint(path: str | Path) -> tuple[ResUNet, EncoderConfig, dict]:
    """(model in eval mode, its config, extra) of a checkpoint written by save_checkpoint."""
    payload = torch.load(Path(path), map_location="cpu", weights_only=True)
    if not isinstance(payload, dict) or payload.get("format") != FORMAT:
        raise ValueError(f"{path} is not a corsair encoder checkpoint (format {FORMAT})")
    config = EncoderConfig(**payload["config"])
    model = config.build()
    model.load_state_dict(payload["state_dict"])
    return model.eval(), config, payload["extra"]

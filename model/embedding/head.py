"""The descriptor head: standardised frozen features -> an embedding, with the shape distribution
as a learned linear base and the MLP predicting a residual on it (the issue's "fusion").

    e(x) = A z_sd + MLP(z)        z = (x - mean) / std,  z_sd its shape-distribution part

Retrieval ranks by the L2 distance between embeddings; the service's index takes it as is.
Checkpoints carry the standardisation and the config, so a checkpoint alone rebuilds the head.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch
from torch import nn

FORMAT = "corsair-embedding-head/1"


@dataclass(frozen=True)
class HeadConfig:
    in_dim: int
    shape_start: int  # the shape distribution's first column in the input
    hidden: int = 128
    out_dim: int = 32
    residual: bool = True  # False: the MLP alone (no shape-distribution base)
    dropout: float = 0.1


class DescriptorHead(nn.Module):
    def __init__(self, config: HeadConfig, mean: np.ndarray, std: np.ndarray):
        super().__init__()
        self.config = config
        self.register_buffer("mean", torch.as_tensor(mean, dtype=torch.float32))
        self.register_buffer("std", torch.as_tensor(std, dtype=torch.float32))
        c = config
        self.mlp = nn.Sequential(
            nn.Dropout(c.dropout), nn.Linear(c.in_dim, c.hidden), nn.ReLU(),
            nn.Linear(c.hidden, c.out_dim),
        )  # fmt: skip
        self.base = nn.Linear(c.in_dim - c.shape_start, c.out_dim, bias=False)
        if not c.residual:
            self.base.requires_grad_(False)
            nn.init.zeros_(self.base.weight)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """x (B, in_dim) frozen features -> (B, out_dim) embeddings."""
        z = (x - self.mean) / self.std
        return self.base(z[:, self.config.shape_start :]) + self.mlp(z)

    def embed(self, x: np.ndarray) -> np.ndarray:
        """numpy (B, in_dim) -> (B, out_dim) float32, eval mode."""
        self.eval()
        with torch.no_grad():
            return self(torch.as_tensor(np.atleast_2d(x), dtype=torch.float32)).numpy()


def save_head(path: str | Path, head: DescriptorHead, extra: dict | None = None) -> None:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    payload = {"format": FORMAT, "config": asdict(head.config),
               "state_dict": head.state_dict(), "extra": extra or {}}  # fmt: skip
    torch.save(payload, path)


def load_head(path: str | Path) -> tuple[DescriptorHead, dict]:
    payload = torch.load(Path(path), map_location="cpu", weights_only=True)
    if not isinstance(payload, dict) or payload.get("format") != FORMAT:
        raise ValueError(f"{path} is not a descriptor-head checkpoint ({FORMAT})")
    config = HeadConfig(**payload["config"])
    state = payload["state_dict"]
    head = DescriptorHead(config, state["mean"].numpy(), state["std"].numpy())
    head.load_state_dict(state)
    return head.eval(), payload["extra"]

"""The CORSAIR encoder (Fig. 3): FCGF's sparse ResUNet plus an embedding head on the bottleneck.

Variants are subclasses that change only class attributes; `ARCHITECTURES` names them, and the
name is what checkpoints and ONNX manifests record.
"""

from __future__ import annotations

import itertools
from collections.abc import Mapping

import torch
import torch.nn.functional as F
from torch import nn

from model.encoder.sparse import ConvBN


class BasicBlock(nn.Module):
    """FCGF's residual block: two submanifold 3x3x3 convs with BatchNorm, identity shortcut."""

    def __init__(self, channels: int):
        super().__init__()
        self.conv1 = ConvBN(channels, channels)
        self.conv2 = ConvBN(channels, channels)

    def forward(self, x: torch.Tensor, kmap: torch.Tensor) -> torch.Tensor:
        out = F.relu(self.conv1(x, kmap))
        return F.relu(self.conv2(out, kmap) + x)


def global_max_pool(h: torch.Tensor, batch: torch.Tensor | None, num_clouds: int) -> torch.Tensor:
    """(B, C) per-cloud maxima of h (N, C) >= 0; batch (N,) cloud indices, None = one cloud."""
    if batch is None:
        return h.amax(dim=0, keepdim=True)  # the exported graph: one ReduceMax
    # h is a ReLU output, so starting from zeros is the same as starting from -inf.
    index = batch[:, None].expand_as(h)
    return h.new_zeros((num_clouds, h.shape[1])).scatter_reduce(0, index, h, "amax")


class EmbeddingHead(nn.Module):
    """g(.) of Sec. IV-B: 1x1 conv on Z(X), global max pool, fully connected layers -> g^X.

    No BatchNorm here: after the pool there is one row per cloud, and training batches are
    1-4 clouds. The output is L2-normalised, so FAISS's L2 distance ranks like cosine.
    """

    def __init__(self, in_channels: int, channels: tuple[int, ...]):
        super().__init__()
        self.conv = nn.Linear(in_channels, channels[0])
        self.fc = nn.ModuleList(nn.Linear(a, b) for a, b in itertools.pairwise(channels))

    def forward(self, z: torch.Tensor, batch: torch.Tensor | None, num_clouds: int):
        g = global_max_pool(F.relu(self.conv(z)), batch, num_clouds)
        for i, fc in enumerate(self.fc):
            g = fc(g) if i == len(self.fc) - 1 else F.relu(fc(g))
        return F.normalize(g, dim=1)


class ResUNet(nn.Module):
    """FCGF's ResUNet (ResUNetBN2 with kernel 3 everywhere) + the CORSAIR embedding head.

    forward(feats, maps): feats (N_s1, in_channels) float32: a constant 1 per voxel as in FCGF,
    or that and rotation-invariant geometry (service/features/invariants.py);
    maps the kernel maps of kernel_maps.build_kernel_maps, by name. Returns local (N_s1,
    out_channels) unit rows, row i for voxel i (sorted-key order), and global (B, EMBED[-1])
    unit rows. conv1 is 3x3x3, not FCGF's 5x5x5: at voxel 0.03 on unit-scale objects the
    receptive field of the s8 level already spans the object, and 27 taps keep one map per level.
    """

    NAME = "resunet"
    CHANNELS = (32, 64, 128, 256)  # encoder outputs at s1, s2, s4, s8
    TR_CHANNELS = (32, 64, 64, 128)  # decoder: conv1_tr (1x1, s1), s1, s2, s4 outputs
    EMBED_CHANNELS = (512, 512, 256)  # 1x1 conv, then the fully connected layers

    def __init__(self, out_channels: int = 32, in_channels: int = 1):
        super().__init__()
        self.out_channels, self.in_channels = out_channels, in_channels
        ch, tr = self.CHANNELS, self.TR_CHANNELS
        self.conv1, self.block1 = ConvBN(in_channels, ch[0]), BasicBlock(ch[0])
        self.conv2, self.block2 = ConvBN(ch[0], ch[1]), BasicBlock(ch[1])
        self.conv3, self.block3 = ConvBN(ch[1], ch[2]), BasicBlock(ch[2])
        self.conv4, self.block4 = ConvBN(ch[2], ch[3]), BasicBlock(ch[3])
        self.conv4_tr, self.block4_tr = ConvBN(ch[3], tr[3]), BasicBlock(tr[3])
        self.conv3_tr, self.block3_tr = ConvBN(ch[2] + tr[3], tr[2]), BasicBlock(tr[2])
        self.conv2_tr, self.block2_tr = ConvBN(ch[1] + tr[2], tr[1]), BasicBlock(tr[1])
        self.conv1_tr = nn.Linear(ch[0] + tr[1], tr[0], bias=False)
        self.final = nn.Linear(tr[0], out_channels)
        self.embedding = EmbeddingHead(ch[3], self.EMBED_CHANNELS)

    @property
    def global_dim(self) -> int:
        return self.EMBED_CHANNELS[-1]

    def encode(self, feats: torch.Tensor, maps: Mapping[str, torch.Tensor]):
        """The encoder's outputs at s1, s2, s4, s8; out_s8 is the bottleneck Z(X)."""
        out_s1 = self.block1(self.conv1(feats, maps["sub_s1"]), maps["sub_s1"])
        out_s2 = self.block2(self.conv2(out_s1, maps["down_s1_s2"]), maps["sub_s2"])
        out_s4 = self.block3(self.conv3(out_s2, maps["down_s2_s4"]), maps["sub_s4"])
        out_s8 = self.block4(self.conv4(out_s4, maps["down_s4_s8"]), maps["sub_s8"])
        return out_s1, out_s2, out_s4, out_s8

    def forward(
        self,
        feats: torch.Tensor,
        maps: Mapping[str, torch.Tensor],
        batch_s8: torch.Tensor | None = None,
        num_clouds: int = 1,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        out_s1, out_s2, out_s4, out_s8 = self.encode(feats, maps)

        # Embedding module on the bottleneck Z(X) = out_s8: the global feature g^X.
        global_ = self.embedding(out_s8, batch_s8, num_clouds)

        # Decoder: transposed convs back to the encoder's voxels, skips concatenated.
        out_s4_tr = self.block4_tr(self.conv4_tr(out_s8, maps["up_s8_s4"]), maps["sub_s4"])
        out = torch.cat([out_s4_tr, out_s4], dim=1)
        out_s2_tr = self.block3_tr(self.conv3_tr(out, maps["up_s4_s2"]), maps["sub_s2"])
        out = torch.cat([out_s2_tr, out_s2], dim=1)
        out_s1_tr = self.block2_tr(self.conv2_tr(out, maps["up_s2_s1"]), maps["sub_s1"])
        out = torch.cat([out_s1_tr, out_s1], dim=1)
        out = self.final(F.relu(self.conv1_tr(out)))

        # Unit-length local features, as the contrastive loss's thresholds assume.
        return F.normalize(out, dim=1), global_

    def describe(self) -> dict:
        """The architecture as recorded in checkpoints and manifests."""
        return {
            "name": self.NAME,
            "class": type(self).__name__,
            "in_channels": self.in_channels,
            "channels": list(self.CHANNELS),
            "tr_channels": list(self.TR_CHANNELS),
            "embed_channels": list(self.EMBED_CHANNELS),
            "out_channels": self.out_channels,
            "kernel_size": 3,
            "norm": "batchnorm, folded into the convolutions at export",
            "parameters": sum(p.numel() for p in self.parameters()),
        }


class ResUNetSmall(ResUNet):
    """Half the channels: about a quarter of the compute, for tests and quick experiments."""

    NAME = "resunet-small"
    CHANNELS = (16, 32, 64, 128)
    TR_CHANNELS = (16, 32, 32, 64)
    EMBED_CHANNELS = (256, 256, 256)


ARCHITECTURES: dict[str, type[ResUNet]] = {cls.NAME: cls for cls in (ResUNet, ResUNetSmall)}


def get_model(name: str, out_channels: int = 32, in_channels: int = 1) -> ResUNet:
    """A freshly initialised encoder of architecture `name` (a key of ARCHITECTURES)."""
    if name not in ARCHITECTURES:
        raise ValueError(f"unknown architecture {name!r}; known: {', '.join(ARCHITECTURES)}")
    return ARCHITECTURES[name](out_channels, in_channels)

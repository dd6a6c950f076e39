"""Sparse 3-D convolution in plain PyTorch: gather each output voxel's neighbours, one matmul.

The kernel maps come from service/features/kernel_maps.py (numpy, outside the graph), so the
exported ONNX graph holds only Concat, Gather, Reshape, MatMul and Add. One module serves
submanifold, strided and transposed convolutions: they differ only in their maps.
"""

from __future__ import annotations

import math
from typing import TypeVar

import torch
from torch import nn

KERNEL_VOLUME = 27  # 3x3x3
ModuleT = TypeVar("ModuleT", bound=nn.Module)


class SparseConv(nn.Module):
    """out[i] = sum_k feats[kmap[i, k]] @ weight[k] (+ bias).

    feats (N_in, C_in) float; kmap (N_out, K) int64 row indices into feats, missing = N_in (a
    zero row is appended, so missing neighbours contribute nothing). weight (K, C_in, C_out):
    weight[k] is the dense kernel's tap at OFFSETS[k] of kernel_maps.py.
    """

    def __init__(self, in_channels: int, out_channels: int, bias: bool = False):
        super().__init__()
        self.in_channels, self.out_channels = in_channels, out_channels
        self.weight = nn.Parameter(torch.empty(KERNEL_VOLUME, in_channels, out_channels))
        self.bias = nn.Parameter(torch.zeros(out_channels)) if bias else None
        # He initialisation over the fan-in of all taps, as for a dense conv feeding a ReLU.
        nn.init.normal_(self.weight, std=math.sqrt(2.0 / (KERNEL_VOLUME * in_channels)))

    def forward(self, feats: torch.Tensor, kmap: torch.Tensor) -> torch.Tensor:
        padded = torch.cat([feats, feats.new_zeros((1, self.in_channels))])
        # index_select, not padded[kmap]: its backward is one index_add, cheaper on CPU.
        gathered = padded.index_select(0, kmap.reshape(-1))
        gathered = gathered.reshape(-1, KERNEL_VOLUME * self.in_channels)
        out = gathered @ self.weight.reshape(KERNEL_VOLUME * self.in_channels, self.out_channels)
        return out if self.bias is None else out + self.bias


class ConvBN(nn.Module):
    """A bias-free sparse convolution followed by BatchNorm over the voxels of the batch.

    BatchNorm, not instance norm: at inference it is a per-channel affine map that `fold` merges
    into the convolution, so local features depend only on the neighbourhood (a partial view and
    a full CAD model see the same statistics) and the graph has no normalisation op.
    """

    def __init__(self, in_channels: int, out_channels: int, momentum: float = 0.1):
        super().__init__()
        self.conv = SparseConv(in_channels, out_channels)
        self.norm: nn.Module = nn.BatchNorm1d(out_channels, momentum=momentum)

    def forward(self, feats: torch.Tensor, kmap: torch.Tensor) -> torch.Tensor:
        return self.norm(self.conv(feats, kmap))

    @torch.no_grad()
    def fold(self) -> None:
        """Merge the norm's running statistics and affine parameters into the conv (eval only)."""
        norm = self.norm
        if not isinstance(norm, nn.BatchNorm1d):
            return
        assert norm.running_var is not None and norm.running_mean is not None  # tracked stats
        scale = norm.weight / torch.sqrt(norm.running_var + norm.eps)
        bias = norm.bias - norm.running_mean * scale
        if self.conv.bias is not None:
            bias = bias + self.conv.bias * scale
        self.conv.weight.mul_(scale)  # broadcasts over the output-channel (last) dimension
        self.conv.bias = nn.Parameter(bias)
        self.norm = nn.Identity()


def fold_batchnorm(model: ModuleT) -> ModuleT:
    """Fold every ConvBN of `model` in place (see ConvBN.fold); returns model, in eval mode."""
    model.eval()
    for module in list(model.modules()):
        if isinstance(module, ConvBN):
            module.fold()
    return model

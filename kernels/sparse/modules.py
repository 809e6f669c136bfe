"""torch.nn modules on SparseTensor: thin wrappers of :mod:`kernels.sparse.functional`.

Parameter names follow MinkowskiEngine (``kernel`` [k^D, C_in, C_out], ``bias`` [1, C_out],
``bn`` inside BatchNorm) so state dicts read alike.
"""
from __future__ import annotations

import torch
from torch import nn

from . import functional as F
from .tensor import SparseTensor

__all__ = ["Conv3d", "Conv2d", "ConvTranspose3d", "ConvTranspose2d", "MaxPool3d", "MaxPool2d",
           "BatchNorm", "ReLU"]


class _ConvBase(nn.Module):
    dimension = 3

    def __init__(self, in_channels: int, out_channels: int, kernel_size: int, stride: int = 1,
                 bias: bool = False):
        super().__init__()
        for name, v in (("in_channels", in_channels), ("out_channels", out_channels),
                        ("kernel_size", kernel_size), ("stride", stride)):
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise ValueError(f"{name} must be a positive int, got {v!r}")
        self.in_channels, self.out_channels = in_channels, out_channels
        self.kernel_size, self.stride = kernel_size, stride
        self.kernel = nn.Parameter(torch.empty(kernel_size ** self.dimension, in_channels,
                                               out_channels))
        self.bias = nn.Parameter(torch.zeros(1, out_channels)) if bias else None
        self.reset_parameters()

    def reset_parameters(self) -> None:
        """Kaiming normal (fan_out, relu) as MinkowskiEngine/TR3D backbones; bias 0."""
        nn.init.kaiming_normal_(self.kernel, mode="fan_out", nonlinearity="relu")
        if self.bias is not None:
            nn.init.zeros_(self.bias)

    @property
    def weight(self) -> nn.Parameter:
        """Alias of ``kernel`` ([k^D, C_in, C_out])."""
        return self.kernel

    def extra_repr(self) -> str:
        return (f"{self.in_channels}, {self.out_channels}, kernel_size={self.kernel_size}, "
                f"stride={self.stride}, bias={self.bias is not None}")


class Conv3d(_ConvBase):
    """Sparse conv: stride 1 submanifold, stride s > 1 onto ``floor(c/(s*ts))*(s*ts)``."""

    def forward(self, x: SparseTensor) -> SparseTensor:
        return F.conv(x, self.kernel, self.kernel_size, self.stride, self.bias)


class Conv2d(Conv3d):
    """Conv3d's 2D counterpart (for BEV tensors, coords (batch, x, y))."""
    dimension = 2


class ConvTranspose3d(_ConvBase):
    """Sparse transposed conv to tensor stride ``ts / stride``.

    generative=True: new output voxels at every kernel offset of every input voxel (TR3D neck);
    else onto a known finer set: ``target``'s coords if given to forward, else the manager's
    default set at that stride.
    """

    def __init__(self, in_channels: int, out_channels: int, kernel_size: int, stride: int = 1,
                 bias: bool = False, generative: bool = False):
        super().__init__(in_channels, out_channels, kernel_size, stride, bias)
        self.generative = bool(generative)

    def forward(self, x: SparseTensor, target: SparseTensor | None = None) -> SparseTensor:
        return F.conv_transpose(x, self.kernel, self.kernel_size, self.stride, self.bias,
                                self.generative, target)

    def extra_repr(self) -> str:
        return super().extra_repr() + f", generative={self.generative}"


class ConvTranspose2d(ConvTranspose3d):
    dimension = 2


class MaxPool3d(nn.Module):
    """Sparse max pool (``stride`` defaults to ``kernel_size`` as in torch)."""

    def __init__(self, kernel_size: int, stride: int | None = None):
        super().__init__()
        self.kernel_size = kernel_size
        self.stride = kernel_size if stride is None else stride

    def forward(self, x: SparseTensor) -> SparseTensor:
        return F.max_pool(x, self.kernel_size, self.stride)

    def extra_repr(self) -> str:
        return f"kernel_size={self.kernel_size}, stride={self.stride}"


MaxPool2d = MaxPool3d  # the pooling code is dimension-agnostic


class BatchNorm(nn.Module):
    """``torch.nn.BatchNorm1d`` over the feats [N, C] (statistics over all voxels of the batch)."""

    def __init__(self, num_features: int, eps: float = 1e-5, momentum: float = 0.1,
                 affine: bool = True, track_running_stats: bool = True):
        super().__init__()
        self.bn = nn.BatchNorm1d(num_features, eps, momentum, affine, track_running_stats)

    def forward(self, x: SparseTensor) -> SparseTensor:
        return x._with_feats(self.bn(x.feats))


class ReLU(nn.Module):
    def __init__(self, inplace: bool = False):
        super().__init__()
        self.inplace = inplace

    def forward(self, x: SparseTensor) -> SparseTensor:
        return x._with_feats(torch.relu_(x.feats) if self.inplace else torch.relu(x.feats))

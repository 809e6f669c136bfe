"""The peer network for the speed comparison: TR3D/TUN3D's backbone + neck + 1x1 heads in spconv 2.x.

Same widths and depths as ``tun3d.model`` (MinkResNet34 stages (3, 4, 6, 3) with 64/128/128/128
planes, TR3D neck with transposed k3 s2 convs and union-add, 1x1 heads on the 16 and 32 cm levels).
Differences forced by spconv's semantics: strided convs and the stem use kernel 2 stride 2 (spconv's
k3 s2 conv dilates the coordinate set, ME's does not; k2 s2 gives ME's output coordinates and has
fewer taps, so the peer is, if anything, favoured); the transposed convs are spconv's
``SparseConvTranspose3d`` (generative, as ME's) followed by ``sparse_add`` (union).

Only importable where spconv is installed (``bench/README.md`` says how it is staged); used by
``bench/model_speed.py``.
"""
from __future__ import annotations

import contextlib
import math

import torch
from torch import nn

import spconv.pytorch as spconv
from spconv.pytorch import functional as spF


def _bn_relu(channels):
    return nn.Sequential(nn.BatchNorm1d(channels), nn.ReLU(inplace=True))


class BasicBlock(spconv.SparseModule):
    """ResNet basic block; ``stride_key`` set: the first conv and the shortcut go down by 2."""

    def __init__(self, cin, cout, key, stride_key=None):
        super().__init__()
        self.conv1 = (spconv.SubMConv3d(cin, cout, 3, bias=False, indice_key=key) if stride_key is None else
                      spconv.SparseConv3d(cin, cout, 2, stride=2, bias=False, indice_key=stride_key))
        self.bn1 = _bn_relu(cout)
        self.conv2 = spconv.SubMConv3d(cout, cout, 3, bias=False, indice_key=key)
        self.bn2 = nn.BatchNorm1d(cout)
        self.downsample = None if stride_key is None else spconv.SparseSequential(
            spconv.SparseConv3d(cin, cout, 2, stride=2, bias=False, indice_key=stride_key),
            nn.BatchNorm1d(cout))

    def forward(self, x):
        identity = x if self.downsample is None else self.downsample(x)
        out = self.conv1(x)
        out = out.replace_feature(self.bn1(out.features))
        out = self.conv2(out)
        out = out.replace_feature(torch.relu(self.bn2(out.features) + identity.features))
        return out


class SpconvTR3D(nn.Module):
    """Backbone + neck + 1x1 heads; returns head outputs (cls, reg) at the 16 and 32 cm levels."""

    def __init__(self, in_channels=3, planes=(64, 128, 128, 128), blocks=(3, 4, 6, 3), n_classes=18):
        super().__init__()
        self.stem = spconv.SparseSequential(
            spconv.SparseConv3d(in_channels, planes[0], 2, stride=2, bias=False, indice_key="stem"),
            nn.BatchNorm1d(planes[0]), nn.ReLU(inplace=True),
            spconv.SparseMaxPool3d(2, 2))
        stages, cin = [], planes[0]
        for i, (cout, n) in enumerate(zip(planes, blocks)):
            layers = [BasicBlock(cin, cout, f"subm{i}", stride_key=f"down{i}")]
            layers += [BasicBlock(cout, cout, f"subm{i}") for _ in range(n - 1)]
            stages.append(spconv.SparseSequential(*layers))
            cin = cout
        self.stages = nn.ModuleList(stages)
        c = planes[-1]
        self.up_2 = spconv.SparseSequential(spconv.SparseConvTranspose3d(c, c, 3, stride=2, padding=1, bias=False),
                                            nn.BatchNorm1d(c), nn.ReLU(inplace=True))
        self.up_1 = spconv.SparseSequential(spconv.SparseConvTranspose3d(c, c, 3, stride=2, padding=1, bias=False),
                                            nn.BatchNorm1d(c), nn.ReLU(inplace=True))
        self.lateral = nn.ModuleList([spconv.SparseSequential(
            spconv.SubMConv3d(c, c, 3, bias=False), nn.BatchNorm1d(c), nn.ReLU(inplace=True)) for _ in range(2)])
        self.out = nn.ModuleList([spconv.SparseSequential(
            spconv.SubMConv3d(c, c, 3, bias=False), nn.BatchNorm1d(c), nn.ReLU(inplace=True)) for _ in range(2)])
        self.cls = nn.Linear(c, n_classes)
        self.reg = nn.Linear(c, 6)

    def forward(self, x):
        x = self.stem(x)
        feats = []
        for stage in self.stages:
            x = stage(x)
            feats.append(x)
        _, l2, l3, l4 = feats
        x = _union_add(self.up_2(l4), l3)
        out_1 = self.out[1](self.lateral[1](x))
        x = _union_add(self.up_1(out_1), l2)
        out_0 = self.out[0](self.lateral[0](x))
        return [(self.cls(o.features), self.reg(o.features)) for o in (out_0, out_1)]


@contextlib.contextmanager
def named_conv_ranges():
    """Within it spconv's conv function (``SparseImplicitGemmFunction``, every conv of the peer)
    runs in profiler ranges ``conv spconv forward|backward <N_in> rows K<volume> <C_in>><C_out>``,
    named like ours in ``bench.model_speed --profile`` (a few microseconds of host time per conv
    more: only for the profiled runs); unwrapped on leaving."""
    gemm = spF.SparseImplicitGemmFunction
    forward, backward = gemm.forward, gemm.backward

    def ranged_forward(ctx, features, filters, *args):
        volume = math.prod(filters.shape[1:-1])  # filters [C_out, *kernel, C_in]
        ctx.range_name = f"{features.shape[0]} rows K{volume} {filters.shape[-1]}>{filters.shape[0]}"
        with torch.profiler.record_function(f"conv spconv forward {ctx.range_name}"):
            return forward(ctx, features, filters, *args)

    def ranged_backward(ctx, *grads):
        with torch.profiler.record_function(f"conv spconv backward {ctx.range_name}"):
            return backward(ctx, *grads)
    gemm.forward, gemm.backward = staticmethod(ranged_forward), staticmethod(ranged_backward)
    try:
        yield
    finally:
        gemm.forward, gemm.backward = staticmethod(forward), staticmethod(backward)


def _union_add(a, b):
    """spconv's sparse_add over the union of two tensors' voxels; it wants one spatial shape, and
    a generative transposed conv's output reaches one voxel past the finer level's."""
    shape = [max(i, j) for i, j in zip(a.spatial_shape, b.spatial_shape)]
    a.spatial_shape = b.spatial_shape = shape
    return spF.sparse_add(a, b)


def to_spconv(coords: torch.Tensor, feats: torch.Tensor, batch_size: int) -> spconv.SparseConvTensor:
    """Our (b, x, y, z) int32 coords -> a spconv tensor (non-negative, spatial shape from the max)."""
    shifted = coords.clone()
    shifted[:, 1:] -= coords[:, 1:].amin(0)
    shape = (shifted[:, 1:].amax(0) + 1).tolist()
    shape = [((s + 63) // 64) * 64 for s in shape]  # multiples of the deepest stride
    return spconv.SparseConvTensor(feats, shifted.int().contiguous(), shape, batch_size)

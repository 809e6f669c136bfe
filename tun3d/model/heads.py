"""Detection head (shared over the 0.16 m and 0.32 m levels) and layout (wall) head."""
from __future__ import annotations

import math

import numpy as np
import torch
from torch import nn

from kernels.sparse import SparseTensor, fold_batchnorm
from tun3d.model.batch import small_to_device

__all__ = ["DetectionHead", "LayoutHead", "quantile_levels", "PRIOR_BIAS"]

PRIOR_BIAS = -math.log((1 - 0.01) / 0.01)  # mmengine bias_init_with_prob(0.01) = -4.595


def quantile_levels(n: int) -> torch.Tensor:
    """The z-quantile levels: [0.995] for n=1, else linspace(0, 1, n) with ends 0.005 / 0.995."""
    if n == 1:
        return torch.tensor([0.995])
    q = torch.linspace(0, 1, n)
    if n:
        q[0], q[-1] = 0.005, 0.995
    return q


class DetectionHead(nn.Module):
    """Per-location class logits and box regression (1x1 convs = linear layers on the feats).

    reg = (dx, dy, dz, log w, log l, log h): centre = p + reg[:3] (metres), size = exp(reg[3:]).
    Init: weights N(0, 0.01), cls bias -4.595 (prior 0.01), reg bias torch's default.
    """

    def __init__(self, in_channels: int, n_classes: int):
        super().__init__()
        self.conv_reg = nn.Linear(in_channels, 6)
        self.conv_cls = nn.Linear(in_channels, n_classes)
        nn.init.normal_(self.conv_reg.weight, std=0.01)
        nn.init.normal_(self.conv_cls.weight, std=0.01)
        nn.init.constant_(self.conv_cls.bias, PRIOR_BIAS)

    def forward(self, x: SparseTensor):
        """-> reg [N,6], cls logits [N,C] for the N voxels of one level."""
        return self.conv_reg(x.feats), self.conv_cls(x.feats)


class _PointwiseBlock(nn.Module):
    """Linear (no bias) - BN - ReLU on feats [M,C]; in inference one GEMM with the BatchNorm folded
    in and the ReLU in its epilogue (``kernels.sparse.fold_batchnorm``)."""

    def __init__(self, channels: int, init_std: float):
        super().__init__()
        self.conv = nn.Linear(channels, channels, bias=False)
        self.norm = nn.BatchNorm1d(channels)
        nn.init.normal_(self.conv.weight, std=init_std)

    def forward(self, x):
        # folded only where x has the parameters' dtype: under autocast the low-precision GEMM
        # would also carry the shift (the unfolded path keeps the BatchNorm in fp32)
        folded = (fold_batchnorm(self.norm, self.conv.weight.t(), None, self.__dict__)
                  if x.dtype == self.conv.weight.dtype else None)
        if folded is None:
            return torch.relu(self.norm(self.conv(x)))
        weight, bias = folded
        return torch._addmm_activation(bias, x, weight)


class LayoutHead(nn.Module):
    """Wall scores and wall parameters from the 0.32 m level (reference ``LayoutHead``).

    bev=True (parameterization "bev"):
      1. feats += z_fusion(z) with z the voxel's height in metres (MLP 1->C->C, ReLUs, BN);
      2. mean over each (batch, x, y) column -> a BEV tensor (``SparseTensor.to_bev``);
    bev=False: the 3D voxels are used directly (the 3D parameterizations).
      3. ``n_convs`` blocks [conv, BN, ReLU]. The reference uses 3x3 2D Minkowski convs on a tensor
         whose coordinates are multiples of 32 with tensor stride 1, so no neighbour is ever
         found: they are exactly 1x1 (linear) layers, which is what we build; their init keeps
         the 3x3 kernel's fan_out (kaiming normal, std sqrt(2 / (9 C))).
      4. cls = linear C->1 (N(0, 0.01), bias -4.595).
      5. z code: the scene's ``n_quantiles`` z-quantiles -> MLP n->h->h->h (ReLUs, BN over the
         cells: it is applied after broadcasting to every cell, as the reference).
      6. reg = linear(C+h -> C+h), ReLU, linear(-> n_params) on [feats, z code], weights N(0, 0.01).
    """

    def __init__(self, in_channels: int, n_params: int, voxel_size: float, bev: bool = True,
                 n_convs: int = 3, n_quantiles: int = 10, z_hidden: int = 32):
        super().__init__()
        self.voxel_size = float(voxel_size)
        self.bev = bool(bev)
        self.n_quantiles = int(n_quantiles)
        if self.bev:
            self.z_fusion = nn.Sequential(nn.Linear(1, in_channels), nn.ReLU(),
                                          nn.Linear(in_channels, in_channels), nn.ReLU(),
                                          nn.BatchNorm1d(in_channels))
        block_std = math.sqrt(2.0 / (9 * in_channels))
        self.conv_blocks = nn.Sequential(*[_PointwiseBlock(in_channels, block_std) for _ in range(n_convs)])
        self.conv_cls = nn.Linear(in_channels, 1)
        nn.init.normal_(self.conv_cls.weight, std=0.01)
        nn.init.constant_(self.conv_cls.bias, PRIOR_BIAS)
        z_dim = 0
        if self.n_quantiles > 0:
            self.z_encoder = nn.Sequential(nn.Linear(self.n_quantiles, z_hidden), nn.ReLU(),
                                           nn.Linear(z_hidden, z_hidden), nn.ReLU(),
                                           nn.Linear(z_hidden, z_hidden), nn.BatchNorm1d(z_hidden))
            levels = quantile_levels(self.n_quantiles)
            self._levels_host = levels.numpy().copy()  # for the ranks, on the host
            self.register_buffer("quantile_levels", levels, persistent=False)
            z_dim = z_hidden
        width = in_channels + z_dim
        self.conv_reg = nn.Sequential(nn.Linear(width, width), nn.ReLU(), nn.Linear(width, n_params))
        nn.init.normal_(self.conv_reg[0].weight, std=0.01)
        nn.init.normal_(self.conv_reg[2].weight, std=0.01)

    def scene_quantiles(self, points: list) -> torch.Tensor:
        """z-quantiles of each scene's points: list of [N_b,3] (finite) -> [B, n_quantiles], the
        bits ``torch.quantile`` gives (linear interpolation between the two nearest ranks) in
        ~10-25 torch ops for the whole batch where ``torch.quantile`` takes 16 per scene: one sort
        of every z (then a stable one by scene), the ranks and weights computed on the host from
        the scenes' sizes as torch computes them (float32) and copied over without a wait for
        the device, one gather and one lerp."""
        sizes = np.array([p.shape[0] for p in points])
        if not len(sizes) or not sizes.all():
            raise ValueError(f"z-quantiles need points in every scene, got sizes {sizes.tolist()}")
        z = points[0][:, 2].float() if len(points) == 1 else torch.cat([p[:, 2] for p in points]).float()
        values, order = torch.sort(z)
        if len(points) > 1:  # group the sorted values by scene, each scene's kept in z order
            scene = torch.repeat_interleave(torch.arange(len(sizes), device=z.device),
                                            small_to_device(sizes, z.device), output_size=z.shape[0])
            values = values[torch.sort(scene[order], stable=True).indices]
        ranks = self._levels_host[None, :] * (sizes[:, None] - 1).astype(np.float32)  # [B, Q] float32
        below = ranks.astype(np.int64)
        starts = (np.cumsum(sizes) - sizes)[:, None]
        index = small_to_device(np.concatenate([below + starts, np.ceil(ranks).astype(np.int64) + starts]),
                                z.device)
        weights = small_to_device(ranks - below.astype(np.float32), z.device)
        below_above = values[index]
        return torch.lerp(below_above[: len(sizes)], below_above[len(sizes):], weights)

    def rows_per_scene(self, x: SparseTensor, n_scenes: int) -> tuple[int, ...]:
        """Locations per scene of the head's output on level ``x`` (python ints, read once per
        coordinate set: ``SparseTensor.batch_counts``); the BEV grid's in BEV."""
        if self.bev:
            return x.manager.batch_counts(x.manager.bev(x.coord_key)[0], n_scenes)
        return x.batch_counts(n_scenes)

    def forward(self, x: SparseTensor, quantiles: torch.Tensor | None):
        """x: the 0.32 m level; quantiles [B, n_quantiles] (None when n_quantiles = 0).

        Returns locations [M,D] (metres; D = 2 for BEV, 3 otherwise), batch index int64 [M],
        cls logits [M,1], raw wall regression [M,n_params].
        """
        if self.bev:
            z = x.coords[:, 3:4].to(x.feats.dtype) * self.voxel_size
            x = x.replace(x.feats + self.z_fusion(z)).to_bev()
        coords = x.coords
        feats = self.conv_blocks(x.feats)
        cls = self.conv_cls(feats)
        batch = coords[:, 0].long()
        if self.n_quantiles > 0:
            feats = torch.cat([feats, self.z_encoder(quantiles.to(feats.dtype)[batch])], dim=1)
        reg = self.conv_reg(feats)
        return coords[:, 1:].float() * self.voxel_size, batch, cls, reg

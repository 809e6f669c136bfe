"""TR3D neck: a top-down pass over backbone stages 2-4 with generative transposed convs."""
from __future__ import annotations

import math

from torch import nn

from kernels.sparse import Conv3d, ConvNorm, ConvTranspose3d

from .backbone import init_convs_and_norms

__all__ = ["TR3DNeck"]


class TR3DNeck(nn.Module):
    """Inputs: the backbone's 4 stage outputs (stage 1 is unused). With L2, L3, L4 at strides
    16, 32, 64::

        x = up_block_2(L4)            generative transposed conv k3 s2 (new voxels) + BN + ReLU
        x = lateral_block_1(L3 + x)   union-add, conv k3 + BN + ReLU;  out_1 = out_block_1(x)
        x = lateral_block_0(L2 + up_block_1(x));                        out_0 = out_block_0(x)

    Returns ``[out_0 (stride 16), out_1 (stride 32)]``, ``out_channels`` each.

    Init as the reference: convs kaiming normal (fan_out); the transposed convs keep
    MinkowskiEngine's default uniform(+-1/sqrt(k^3 * C_out)) (mmdet3d's init skips them); BN 1/0.
    """

    def __init__(self, in_channels=(128, 128, 128), out_channels: int = 128):
        super().__init__()
        c2, c3, c4 = in_channels
        self.up_block_2 = ConvNorm(ConvTranspose3d(c4, c3, 3, 2, generative=True))
        self.up_block_1 = ConvNorm(ConvTranspose3d(c3, c2, 3, 2, generative=True))
        self.lateral_block_1 = ConvNorm(Conv3d(c3, c3, 3))
        self.lateral_block_0 = ConvNorm(Conv3d(c2, c2, 3))
        self.out_block_1 = ConvNorm(Conv3d(c3, out_channels, 3))
        self.out_block_0 = ConvNorm(Conv3d(c2, out_channels, 3))
        self.reset_parameters()

    def reset_parameters(self) -> None:
        init_convs_and_norms(self)
        for m in self.modules():
            if isinstance(m, ConvTranspose3d):
                bound = 1.0 / math.sqrt(m.kernel.shape[0] * m.out_channels)
                nn.init.uniform_(m.kernel, -bound, bound)

    def forward(self, stages: list) -> list:
        _, l2, l3, l4 = stages
        x = self.lateral_block_1(l3 + self.up_block_2(l4))
        out_1 = self.out_block_1(x)
        x = self.lateral_block_0(l2 + self.up_block_1(x))
        out_0 = self.out_block_0(x)
        return [out_0, out_1]

"""MinkResNet backbone (TR3D's variant: BatchNorm stem, max 128 channels) on kernels.sparse."""
from __future__ import annotations

from torch import nn

from kernels.sparse import BatchNorm, Conv3d, MaxPool3d, SparseTensor, conv_norm

__all__ = ["BasicBlock", "MinkResNet", "init_convs_and_norms"]


def init_convs_and_norms(module: nn.Module) -> None:
    """MinkowskiEngine / mmdet3d init of every sparse conv and norm inside ``module``: kaiming
    normal (fan_out, relu) conv kernels, BatchNorm weight 1 and bias 0."""
    for m in module.modules():
        if isinstance(m, Conv3d):
            nn.init.kaiming_normal_(m.kernel, mode="fan_out", nonlinearity="relu")
        elif isinstance(m, BatchNorm):
            nn.init.ones_(m.bn.weight)
            nn.init.zeros_(m.bn.bias)


class BasicBlock(nn.Module):
    """ResNet basic block: conv3-BN-ReLU-conv3-BN + shortcut, ReLU. ``stride`` 2 halves the grid
    (strided conv, output voxels ``floor(c / 2ts) * 2ts``); the shortcut is then conv1x1(s2)-BN."""

    def __init__(self, in_channels: int, channels: int, stride: int = 1):
        super().__init__()
        self.conv1 = Conv3d(in_channels, channels, 3, stride)
        self.norm1 = BatchNorm(channels)
        self.conv2 = Conv3d(channels, channels, 3, 1)
        self.norm2 = BatchNorm(channels)
        self.downsample = None
        if stride != 1 or in_channels != channels:
            self.downsample = nn.Sequential(Conv3d(in_channels, channels, 1, stride), BatchNorm(channels))

    def forward(self, x: SparseTensor) -> SparseTensor:
        out = conv_norm(self.conv1, self.norm1, x, relu=True)
        identity = x if self.downsample is None else conv_norm(*self.downsample, x)
        return conv_norm(self.conv2, self.norm2, out, relu=True, residual=identity)


class MinkResNet(nn.Module):
    """Stem conv3(s2)-BN-ReLU-maxpool2(s2), then 4 stages of ``blocks[i]`` basic blocks with
    ``planes[i]`` channels, each starting with stride 2. For a 1 cm input the stage outputs have
    tensor strides 8, 16, 32, 64 (0.08 / 0.16 / 0.32 / 0.64 m).

    Init as MinkowskiEngine / mmdet3d: kaiming normal (fan_out, relu) convs, BN weight 1, bias 0.
    """

    def __init__(self, in_channels: int = 3, planes=(64, 128, 128, 128), blocks=(3, 4, 6, 3)):
        super().__init__()
        stem = planes[0]
        self.conv1 = Conv3d(in_channels, stem, 3, stride=2)
        self.norm1 = BatchNorm(stem)
        self.maxpool = MaxPool3d(2, 2)
        layers, channels = [], stem
        for n_blocks, width in zip(blocks, planes):
            stage = [BasicBlock(channels, width, stride=2)]
            stage += [BasicBlock(width, width) for _ in range(n_blocks - 1)]
            layers.append(nn.Sequential(*stage))
            channels = width
        self.layer1, self.layer2, self.layer3, self.layer4 = layers
        self.out_channels = tuple(planes)
        self.reset_parameters()

    def reset_parameters(self) -> None:
        init_convs_and_norms(self)

    def forward(self, x: SparseTensor) -> list:
        """x: input voxels (stride 1) -> the 4 stage outputs."""
        x = self.maxpool(conv_norm(self.conv1, self.norm1, x, relu=True))
        outs = []
        for layer in (self.layer1, self.layer2, self.layer3, self.layer4):
            x = layer(x)
            outs.append(x)
        return outs

"""kernels.sparse: sparse voxel tensors and convolutions with MinkowskiEngine semantics.

``SparseTensor(feats [N, C], coords int32 [N, 4] (batch, x, y, z), stride=1)``; modules
``Conv3d`` (stride 1 submanifold, stride s strided), ``ConvTranspose3d`` (``generative=True`` for
TR3D's neck), ``MaxPool3d``, ``BatchNorm``, ``ReLU`` and 2D counterparts for BEV tensors;
``a + b`` (union-add), :func:`cat`, ``SparseTensor.to_bev()``. Kernel maps are Warp hash-table
kernels, cached per coordinate manager; feature math is torch gather -> GEMM -> scatter.
"""
from .functional import conv, conv_transpose, kernel_from_dense, kernel_to_dense, max_pool
from .kmap import KernelMap, kernel_offsets
from .modules import (BatchNorm, Conv2d, Conv3d, ConvTranspose2d, ConvTranspose3d, MaxPool2d,
                      MaxPool3d, ReLU)
from .tensor import CoordinateManager, SparseTensor, cat

__all__ = [
    "SparseTensor", "CoordinateManager", "cat", "KernelMap", "kernel_offsets",
    "conv", "conv_transpose", "max_pool", "kernel_from_dense", "kernel_to_dense",
    "Conv3d", "Conv2d", "ConvTranspose3d", "ConvTranspose2d", "MaxPool3d", "MaxPool2d",
    "BatchNorm", "ReLU",
]

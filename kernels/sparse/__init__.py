"""kernels.sparse: sparse voxel tensors and convolutions with MinkowskiEngine semantics.

    import kernels.sparse as sp
    x = sp.SparseTensor(feats, coords)                 # feats [N, C]; coords int32 [N, 4] (b, x, y, z)
    y = sp.Conv3d(C, 64, 3, stride=2)(x)               # coords floor(c / 2) * 2, y.stride == 2
    y = sp.ReLU()(sp.BatchNorm(64)(sp.Conv3d(64, 64, 3)(y)))   # submanifold: y's coords kept
    up = sp.ConvTranspose3d(64, 64, 3, 2, generative=True)(y)  # new voxels at stride 1
    z = sp.Conv3d(C, 64, 1)(x) + up                    # union-add (one stride, new coords)
    bev = z.to_bev()                                   # 2D tensor: mean over z per (b, x, y)

Every tensor derived from one input shares a :class:`CoordinateManager`: coordinate sets, their
Warp hash tables and every kernel map are built once and reused by all convs of a level (and by a
second forward). Kernel offsets are ordered x fastest (MinkowskiEngine's order for odd kernels);
weights are ``[k^D, C_in, C_out]`` (cross-correlation; ``kernel_from_dense`` / ``kernel_to_dense``
convert from / to torch's dense layout). Feature math is gather -> GEMM -> scatter on the feats'
device and dtype (autocast-aware; the gather layout's row gathers are one Warp kernel on CUDA,
:mod:`kernels.sparse.rows`; in fp16 / bf16 CUDA training every conv of channels multiples of 64
runs on the gather layout with its gather and GEMM in one tensor-core Warp kernel,
:mod:`kernels.sparse.mma_conv`), or, opt-in, implicit-GEMM Warp tile kernels
(:mod:`kernels.sparse.tile_conv`). 2D counterparts (``Conv2d``, ...) run on BEV tensors.
"""
from .functional import conv, conv_transpose, kernel_from_dense, kernel_to_dense, max_pool
from .kmap import KernelMap, kernel_offsets
from .modules import (BatchNorm, Conv2d, Conv3d, ConvNorm, ConvTranspose2d, ConvTranspose3d,
                      MaxPool2d, MaxPool3d, ReLU, conv_norm, fold_batchnorm)
from .tensor import CoordinateManager, SparseTensor, cat

__all__ = [
    "SparseTensor", "CoordinateManager", "cat", "KernelMap", "kernel_offsets",
    "conv", "conv_transpose", "max_pool", "kernel_from_dense", "kernel_to_dense",
    "Conv3d", "Conv2d", "ConvTranspose3d", "ConvTranspose2d", "MaxPool3d", "MaxPool2d",
    "BatchNorm", "ReLU", "ConvNorm", "conv_norm", "fold_batchnorm",
]

"""Implicit-GEMM sparse convolution: one Warp tile kernel per conv direction (experimental).

A block of ``TILE_ROWS`` centres of a kernel map (``KernelMap.tile_nbr``: [K, M'] partners, -1 for
none, padded to whole blocks) walks the K offsets and multiplies each offset's partner rows by
that offset's weight on the block's tile cores (``wp.tile_matmul``), accumulating in fp32:

- :func:`gather_conv`: ``dst[m] = sum_k src[nbr[k, m]] @ W[k]``, one store per block, no scatter
  (a conv's forward, a transposed conv's input gradient);
- :func:`scatter_conv`: ``dst[nbr[k, m]] += src[m] @ W[k]`` through atomic adds (a transposed
  conv's forward, a conv's input gradient).

Neither the gathered rows nor the per-offset products are written to memory, unlike the pair
path of :mod:`kernels.sparse.functional` (gather, one ``mm`` per offset, ``index_add_``).
Channels up to ``MAX_CHANNELS``; fp32, fp16 and bf16 feats (bf16 kernels have no Warp adjoint,
which is not used here). Off by default (``functional.TILE_CONV``) until a GPU run measures it.
"""
# (no ``from __future__ import annotations``: Warp evaluates the kernels' annotations, which name
# variables of the enclosing factory)
import functools

import torch
import warp as wp  # kernels are only defined here; runtime.launch initialises Warp on first use

from ..runtime import launch

TILE_ROWS = 64        # centres per block
BLOCK_THREADS = 128   # threads per block on CUDA (CPU runs a block on one thread)
MAX_CHANNELS = 128    # the block's tiles (rows x C_in, C_in x C_out, rows x C_out) stay in shared memory

_WARP_DTYPES = {torch.float32: wp.float32, torch.float16: wp.float16, torch.bfloat16: wp.bfloat16}


def supports(c_in: int, c_out: int, dtype: torch.dtype) -> bool:
    """Whether the tile kernels take a conv of these channels and dtype."""
    return max(c_in, c_out) <= MAX_CHANNELS and dtype in _WARP_DTYPES


@functools.cache
def _kernel(scatter: bool, volume: int, c_src: int, c_dst: int, dtype: torch.dtype):
    """The tile kernel of one direction, offset count, channel pair and dtype (compiled once)."""
    t = _WARP_DTYPES[dtype]
    rows = TILE_ROWS

    @wp.kernel(module="unique", module_options={"enable_backward": False})
    def gather(src: wp.array2d(dtype=t), weight: wp.array3d(dtype=t),
               nbr: wp.array2d(dtype=wp.int32), dst: wp.array2d(dtype=t)):
        block = wp.tid()
        acc = wp.tile_zeros(shape=(rows, c_dst), dtype=wp.float32)
        for k in range(volume):
            idx = wp.tile_load(nbr[k], shape=rows, offset=block * rows)
            rows_k = wp.tile_load_indexed(src, indices=idx, shape=(rows, c_src), offset=(0, 0), axis=0)
            wp.tile_matmul(rows_k, wp.tile_load(weight[k], shape=(c_src, c_dst)), acc)
        wp.tile_store(dst, wp.tile_astype(acc, t), offset=(block * rows, 0))

    @wp.kernel(module="unique", module_options={"enable_backward": False})
    def scatter_add(src: wp.array2d(dtype=t), weight: wp.array3d(dtype=t),
                    nbr: wp.array2d(dtype=wp.int32), dst: wp.array2d(dtype=wp.float32)):
        block = wp.tid()
        centre_rows = wp.tile_load(src, shape=(rows, c_src), offset=(block * rows, 0))
        for k in range(volume):
            idx = wp.tile_load(nbr[k], shape=rows, offset=block * rows)
            part = wp.tile_zeros(shape=(rows, c_dst), dtype=wp.float32)
            wp.tile_matmul(centre_rows, wp.tile_load(weight[k], shape=(c_src, c_dst)), part)
            wp.tile_atomic_add_indexed(dst, indices=idx, t=part, offset=(0, 0), axis=0)

    return scatter_add if scatter else gather


def _check(src: torch.Tensor, weight: torch.Tensor, nbr: torch.Tensor) -> None:
    if not supports(weight.shape[1], weight.shape[2], src.dtype):
        raise ValueError(f"tile conv takes up to {MAX_CHANNELS} channels in fp32/fp16/bf16, got "
                         f"{weight.shape[1]}->{weight.shape[2]} in {src.dtype}")
    if nbr.shape[1] % TILE_ROWS or nbr.shape[0] != weight.shape[0] or src.dtype != weight.dtype:
        raise ValueError(f"tile conv: nbr {tuple(nbr.shape)} must have {weight.shape[0]} rows and "
                         f"whole blocks of {TILE_ROWS}; weight {weight.dtype} must match src {src.dtype}")


def gather_conv(src: torch.Tensor, weight: torch.Tensor, nbr: torch.Tensor, n_centres: int) -> torch.Tensor:
    """[n_centres, C_dst]: ``dst[m] = sum_k src[nbr[k, m]] @ weight[k]``.

    src [N, C_src], weight [K, C_src, C_dst] (same dtype), nbr int32 [K, M'] (``tile_nbr``)."""
    _check(src, weight, nbr)
    dst = src.new_empty(nbr.shape[1], weight.shape[2])
    kernel = _kernel(False, weight.shape[0], weight.shape[1], weight.shape[2], src.dtype)
    launch(kernel, nbr.shape[1] // TILE_ROWS, [src.contiguous(), weight.contiguous(), nbr, dst],
           src.device, block_dim=BLOCK_THREADS)
    return dst[:n_centres]


def scatter_conv(src: torch.Tensor, weight: torch.Tensor, nbr: torch.Tensor, n_dst: int) -> torch.Tensor:
    """[n_dst, C_dst] in src's dtype: ``dst[nbr[k, m]] += src[m] @ weight[k]`` over the centres m
    (src [M, C_src] with M <= M'), accumulated in fp32."""
    _check(src, weight, nbr)
    if src.shape[0] != nbr.shape[1]:  # whole blocks of centre rows, the padding rows zero
        src = torch.cat([src, src.new_zeros(nbr.shape[1] - src.shape[0], src.shape[1])])
    dst = torch.zeros(n_dst, weight.shape[2], dtype=torch.float32, device=src.device)
    kernel = _kernel(True, weight.shape[0], weight.shape[1], weight.shape[2], src.dtype)
    launch(kernel, nbr.shape[1] // TILE_ROWS, [src.contiguous(), weight.contiguous(), nbr, dst],
           src.device, block_dim=BLOCK_THREADS)
    return dst.to(src.dtype)

"""Implicit-GEMM sparse convolution: Warp tile kernels for a conv and its gradients (experimental).

A kernel map's :class:`TileTable` (``KernelMap.tile``) lists its centres in blocks of ``TILE_ROWS``,
sorted so that a block's centres have partners at the same few offsets. A block walks the K
offsets, skips those where none of its centres has a partner, and multiplies each other offset's
partner rows by that offset's weight (``wp.tile_matmul``, through cuBLASDx on CUDA), accumulating
in fp32:

- :func:`gather_conv`: ``dst[m] = sum_k src[nbr[k, m]] @ W[k]``, one store per block, no scatter
  (a conv's forward, a transposed conv's input gradient);
- :func:`scatter_conv`: ``dst[nbr[k, m]] += src[m] @ W[k]`` through atomic adds (a transposed
  conv's forward, a conv's input gradient);
- :func:`weight_grad`: ``grad_W[k] = sum in_rows^T @ grad_rows`` over the pairs of offset k, one
  partial sum per chunk of blocks, added atomically.

Neither the gathered rows nor the per-offset products are written to memory, unlike the pair
path of :mod:`kernels.sparse.functional` (gather, one ``mm`` per offset, ``index_add_``).
Channels up to ``MAX_CHANNELS``; fp32, fp16 and bf16 feats (bf16 kernels have no Warp adjoint,
which is not used here). Off by default (``functional.TILE_MIN_FILL``): slower than the pair
and padded layouts in the networks measured so far (bench/README.md).
"""
# (no ``from __future__ import annotations``: Warp evaluates the kernels' annotations, which name
# variables of the enclosing factory)
import functools
from typing import NamedTuple

import torch
import warp as wp  # kernels are only defined here; runtime.launch initialises Warp on first use

from ..runtime import launch

TILE_ROWS = 64        # centres per block
BLOCK_THREADS = 128   # threads per block on CUDA (CPU runs a block on one thread)
MAX_CHANNELS = 128    # the block's tiles (rows x C_in, C_in x cols, rows x cols) stay in shared memory
TILE_COLS = 64        # output channels per block (C_out a multiple of it splits; else one block takes all)
BLOCKS_PER_CHUNK = 16  # blocks of centres one weight-gradient block sums before its atomic add

# the float dtypes the tile kernels (and those of kernels.sparse.pooling and rows.add_rows) take,
# with their Warp types
WARP_FLOAT_TYPES = {torch.float32: wp.float32, torch.float16: wp.float16, torch.bfloat16: wp.bfloat16}

# no adjoints (bf16 tile_matmul has none; autograd is torch's); loops stay loops: an unrolled loop
# gives every iteration its own shared-memory tiles (27 offsets x 128 channels would not fit); the
# block size the kernels launch with, so that a module compiled ahead of time has the launch's hash
_MODULE_OPTIONS = {"enable_backward": False, "max_unroll": 1, "block_dim": BLOCK_THREADS}


class TileTable(NamedTuple):
    """A kernel map's table for the tile kernels, rows in blocks of ``TILE_ROWS`` (M' rows in all,
    -1 padding past the last centre)."""
    order: torch.Tensor   # int32 [M']: the centre of row r
    nbr: torch.Tensor     # int32 [K, M']: the partner of row r's centre at offset k, -1 for none
    active: torch.Tensor  # int32 [K, M' / TILE_ROWS]: 1 where block b has a partner at offset k


def supports(c_in: int, c_out: int, dtype: torch.dtype) -> bool:
    """Whether the tile kernels take a conv of these channels and dtype."""
    return max(c_in, c_out) <= MAX_CHANNELS and dtype in WARP_FLOAT_TYPES


def _cols(c_dst: int) -> int:
    """Output channels one block computes: ``TILE_COLS`` where they divide C_out, else all: a
    128 x 128 fp32 weight tile alone would take 64 KiB of the SM's shared memory per block."""
    return TILE_COLS if c_dst % TILE_COLS == 0 else c_dst


@functools.cache
def _kernel(scatter: bool, volume: int, c_src: int, c_dst: int, dtype: torch.dtype):
    """The tile kernel of one direction, offset count, channel pair and dtype (compiled once):
    block (b, j) computes the ``_cols(c_dst)`` output channels j of block b of centres."""
    t = WARP_FLOAT_TYPES[dtype]
    rows, cols = TILE_ROWS, _cols(c_dst)
    if scatter:
        @wp.kernel(module="unique", module_options=_MODULE_OPTIONS)
        def scatter_add(src: wp.array2d(dtype=t), weight: wp.array3d(dtype=t),
                        order: wp.array(dtype=wp.int32), nbr: wp.array2d(dtype=wp.int32),
                        active: wp.array2d(dtype=wp.int32), dst: wp.array2d(dtype=wp.float32)):
            block, col = wp.tid()
            centres = wp.tile_load(order, shape=rows, offset=block * rows)
            centre_rows = wp.tile_load_indexed(src, indices=centres, shape=(rows, c_src), offset=(0, 0), axis=0)
            for k in range(volume):
                if active[k, block] != 0:
                    idx = wp.tile_load(nbr[k], shape=rows, offset=block * rows)
                    part = wp.tile_zeros(shape=(rows, cols), dtype=wp.float32)
                    w_k = wp.tile_load(weight[k], shape=(c_src, cols), offset=(0, col * cols))
                    wp.tile_matmul(centre_rows, w_k, part)
                    wp.tile_atomic_add_indexed(dst, indices=idx, t=part, offset=(0, col * cols), axis=0)
        return scatter_add

    @wp.kernel(module="unique", module_options=_MODULE_OPTIONS)
    def gather(src: wp.array2d(dtype=t), weight: wp.array3d(dtype=t),
               order: wp.array(dtype=wp.int32), nbr: wp.array2d(dtype=wp.int32),
               active: wp.array2d(dtype=wp.int32), dst: wp.array2d(dtype=t)):
        block, col = wp.tid()
        acc = wp.tile_zeros(shape=(rows, cols), dtype=wp.float32)
        for k in range(volume):
            if active[k, block] != 0:
                idx = wp.tile_load(nbr[k], shape=rows, offset=block * rows)
                rows_k = wp.tile_load_indexed(src, indices=idx, shape=(rows, c_src), offset=(0, 0), axis=0)
                wp.tile_matmul(rows_k, wp.tile_load(weight[k], shape=(c_src, cols), offset=(0, col * cols)), acc)
        centres = wp.tile_load(order, shape=rows, offset=block * rows)
        wp.tile_store_indexed(dst, indices=centres, t=wp.tile_astype(acc, t), offset=(0, col * cols), axis=0)
    return gather


@functools.cache
def _weight_grad_kernel(gather_inputs: bool, c_in: int, c_out: int, dtype: torch.dtype):
    """The weight-gradient tile kernel: block (k, chunk, j) sums ``in_rows^T @ grad_rows`` (output
    channels j, as in :func:`_kernel`) over the ``BLOCKS_PER_CHUNK`` blocks of centres of its chunk,
    then adds the sum to ``grad_w[k]`` atomically. The inputs are gathered through nbr when the
    centres are the outputs (``gather_inputs``), else the output gradients are."""
    t = WARP_FLOAT_TYPES[dtype]
    rows, cols, chunk_blocks = TILE_ROWS, _cols(c_out), BLOCKS_PER_CHUNK

    @wp.kernel(module="unique", module_options=_MODULE_OPTIONS)
    def weight_grad(feats: wp.array2d(dtype=t), grad_out: wp.array2d(dtype=t),
                    order: wp.array(dtype=wp.int32), nbr: wp.array2d(dtype=wp.int32),
                    active: wp.array2d(dtype=wp.int32), n_blocks: int, grad_w: wp.array3d(dtype=wp.float32)):
        k, chunk, col = wp.tid()
        acc = wp.tile_zeros(shape=(c_in, cols), dtype=wp.float32)
        for j in range(chunk_blocks):
            block = chunk * chunk_blocks + j
            if block < n_blocks:
                if active[k, block] == 0:
                    continue
                idx = wp.tile_load(nbr[k], shape=rows, offset=block * rows)
                centres = wp.tile_load(order, shape=rows, offset=block * rows)
                if wp.static(gather_inputs):
                    ins = wp.tile_load_indexed(feats, indices=idx, shape=(rows, c_in), offset=(0, 0), axis=0)
                    grads = wp.tile_load_indexed(grad_out, indices=centres, shape=(rows, cols), offset=(0, col * cols), axis=0)
                else:
                    ins = wp.tile_load_indexed(feats, indices=centres, shape=(rows, c_in), offset=(0, 0), axis=0)
                    grads = wp.tile_load_indexed(grad_out, indices=idx, shape=(rows, cols), offset=(0, col * cols), axis=0)
                wp.tile_matmul(wp.tile_transpose(ins), grads, acc)
        wp.tile_atomic_add(grad_w[k], acc, offset=(0, col * cols))

    return weight_grad


def _check(dtype: torch.dtype, other_dtype: torch.dtype, c_in: int, c_out: int, volume: int,
           table: TileTable) -> None:
    """Raise ValueError unless the tile kernels take this conv (other_dtype: the weight's or the
    output gradient's, which must match the feats')."""
    if not supports(c_in, c_out, dtype):
        raise ValueError(f"tile conv takes up to {MAX_CHANNELS} channels in fp32/fp16/bf16, got "
                         f"{c_in}->{c_out} in {dtype}")
    rows = table.order.shape[0]
    if rows % TILE_ROWS or tuple(table.nbr.shape) != (volume, rows):
        raise ValueError(f"tile conv: nbr {tuple(table.nbr.shape)} must be [{volume}, {rows}] and "
                         f"{rows} rows whole blocks of {TILE_ROWS}")
    if tuple(table.active.shape) != (volume, rows // TILE_ROWS):
        raise ValueError(f"tile conv: active must be [{volume}, {rows // TILE_ROWS}], got "
                         f"{tuple(table.active.shape)}")
    if any(t.dtype != torch.int32 for t in table):
        raise ValueError(f"tile conv: the table must be int32, got {[str(t.dtype) for t in table]}")
    if other_dtype != dtype:
        raise ValueError(f"tile conv: {other_dtype} must match the feats' {dtype}")


def _launch(kernel, dim, src: torch.Tensor, other: torch.Tensor, table: TileTable, *outputs) -> None:
    launch(kernel, dim, [src.contiguous(), other.contiguous(), *table, *outputs], src.device,
           block_dim=BLOCK_THREADS)


def gather_conv(src: torch.Tensor, weight: torch.Tensor, table: TileTable, n_centres: int) -> torch.Tensor:
    """[n_centres, C_dst]: ``dst[m] = sum_k src[nbr[k, m]] @ weight[k]``.

    src [N, C_src], weight [K, C_src, C_dst] (same dtype), table: the map's ``KernelMap.tile``."""
    _check(src.dtype, weight.dtype, *weight.shape[1:], weight.shape[0], table)
    dst = src.new_empty(n_centres, weight.shape[2])
    kernel = _kernel(False, weight.shape[0], weight.shape[1], weight.shape[2], src.dtype)
    _launch(kernel, (table.order.shape[0] // TILE_ROWS, weight.shape[2] // _cols(weight.shape[2])),
            src, weight, table, dst)
    return dst


def scatter_conv(src: torch.Tensor, weight: torch.Tensor, table: TileTable, n_dst: int) -> torch.Tensor:
    """[n_dst, C_dst] in src's dtype: ``dst[nbr[k, m]] += src[m] @ weight[k]`` over the centres m
    (src [M, C_src]), accumulated in fp32; table as in :func:`gather_conv`."""
    _check(src.dtype, weight.dtype, *weight.shape[1:], weight.shape[0], table)
    dst = torch.zeros(n_dst, weight.shape[2], dtype=torch.float32, device=src.device)
    kernel = _kernel(True, weight.shape[0], weight.shape[1], weight.shape[2], src.dtype)
    _launch(kernel, (table.order.shape[0] // TILE_ROWS, weight.shape[2] // _cols(weight.shape[2])),
            src, weight, table, dst)
    return dst.to(src.dtype)


def weight_grad(feats: torch.Tensor, grad_out: torch.Tensor, table: TileTable,
                centre_is_out: bool) -> torch.Tensor:
    """float32 [K, C_in, C_out]: ``sum over pairs (i, o) of offset k of feats[i]^T grad_out[o]``,
    the pairs read from the table (its centres are the outputs o when ``centre_is_out``, else the
    inputs i)."""
    _check(feats.dtype, grad_out.dtype, feats.shape[1], grad_out.shape[1], table.nbr.shape[0], table)
    volume = table.nbr.shape[0]
    grad_w = torch.zeros(volume, feats.shape[1], grad_out.shape[1], dtype=torch.float32,
                         device=feats.device)
    n_blocks = table.order.shape[0] // TILE_ROWS
    kernel = _weight_grad_kernel(centre_is_out, feats.shape[1], grad_out.shape[1], feats.dtype)
    n_cols = grad_out.shape[1] // _cols(grad_out.shape[1])
    _launch(kernel, (volume, -(-n_blocks // BLOCKS_PER_CHUNK), n_cols), feats, grad_out, table, n_blocks, grad_w)
    return grad_w

"""Sparse conv / transposed conv / max pool as plain functions on SparseTensor (autograd-aware).

Feature math is gather -> GEMM (-> scatter), in one of three layouts of the kernel map (chosen by
size and device, see :func:`_layout`): on the pair lists, for each group of offsets one
``index_select`` of the source rows, one ``mm`` per offset into a shared buffer, one
``index_add_`` into the destination, the identity offset (centre tap of a submanifold conv) as a
plain GEMM; on the padded [M, K] neighbour table, one gather and one GEMM over all offsets
(im2col for a conv, its adjoint for a transposed conv); or the gather layout (CPU inference and
CUDA training by default): blocks of output rows, each one gather of its K partners per row (the
output side's table, :attr:`KernelMap.out_table`) into a reused buffer and one GEMM straight into
the output rows, no scatter (its backward on a submanifold map: the output gradient gathered the
same way once, for the mirrored forward and a weight-gradient GEMM per block). The padded and
gather layouts' gathers are :func:`kernels.sparse.rows.gather_rows`; on CUDA in fp16 / bf16 the
gather layout's gathers and GEMMs are instead one tensor-core kernel each
(:mod:`kernels.sparse.mma_conv`, :data:`MMA_GATHER`), its input gradients included, and every
training conv those kernels take runs on the gather layout (:data:`MMA_MIN_FILL`). The opt-in
tile layout is :mod:`kernels.sparse.tile_conv`. In inference the bias is added inside the GEMM
where the layout allows. Everything runs on the feats' device in the feats' dtype (under
autocast: autocast's dtype), with fp32 accumulation inside each ``mm`` and, for 16-bit feats, fp32
scatters and weight-gradient sums (:func:`~kernels.sparse.tensor.sum_dtype`). Weights are
``[K, C_in, C_out]`` with offsets ordered as in :mod:`kernels.sparse.kmap` (x fastest).
"""
from __future__ import annotations

import contextlib

import torch

from ..runtime import check_tensor
from . import mma_conv, pooling, rows, tile_conv
from .kmap import KernelMap
from .tensor import SparseTensor, sum_dtype

__all__ = ["conv", "conv_transpose", "max_pool", "kernel_from_dense", "kernel_to_dense"]

# rows x channels of one gathered block of the pair path, per device type: bounds its temporary
# memory; on CPU a block of 4 MiB (fp32) stays in cache from its gather through its GEMMs to its
# scatter (and is not a fresh page-faulted allocation each time), 2-3x faster than 64 MiB blocks.
_BLOCK_ELEMENTS = {"cuda": 1 << 24, "cpu": 1 << 20}

# Largest K * centres * channels for which a conv runs on the padded neighbour table (one gather
# and one GEMM over all K offsets, 3-4 launches, but K / neighbours times the FLOPs) instead of
# the pair lists (one GEMM per offset, about K + 3 launches). Small levels on CUDA are bound by
# launches; on CPU the extra FLOPs cost more than the calls. Tune with bench/sparse_conv.py and
# ``bench.model_speed --padded-max-elements``. Per device type: (convs that need a gradient,
# inference convs). H100, 2 configs: an inference limit of 2^28 instead of 2^25 made the forward
# 2-14 % faster in both; as the training limit it sped one config's step up 11 % and slowed the
# other's 5 % (bench/README.md), so training keeps 2^25. The padded gather of an inference conv
# may then take up to 1 GiB (fp32).
PADDED_MAX_ELEMENTS = {"cuda": (1 << 25, 1 << 28), "cpu": (0, 0)}


# Padded layout for maps centred on their inputs (transposed convs), per device type: (convs that
# need a gradient, inference convs), None: never; whatever the size limit above, when the pairs
# fill at least this fraction of the input side's table (pairs / (K x inputs)). A generative
# transposed conv fills it completely (every offset of every input is an output), so the padded
# layout runs it as one GEMM over all offsets, one scatter, and in the backward one gather of the
# output gradient for both gradients, with no padding rows: H100, 2026-12-22, the `scannet`
# batch-8 neck's 35k -> 326k voxel one (128 channels; ``bench.model_forward --convs 8
# --train-layouts --time-layouts``), forward + backward 2.59 ms in fp16 and 4.21 in fp32 against
# 5.91 and 7.61 on the pair path (its output side fills 0.11 of K x outputs) and 6.84 / 21.09 on
# the gather layout. Tables filled less (transposed convs onto known coordinates) are untimed and
# keep the rules below. CUDA inference: by the size limit alone (the fill is a count read back
# from the device, which inference's layout choice otherwise never waits for; its 2^28 limit
# already takes these convs). CPU: off (its training keeps the pair path, see below).
PADDED_MIN_INPUT_FILL = {"cuda": (0.8, None), "cpu": (None, None)}


# Gather layout (per device type: (convs that need a gradient in fp32, the same in fp16 / bf16,
# inference convs); None: never): used when the pairs fill at least this fraction of the output
# table (pairs / (K * outputs)), i.e. when at most 1 - fill of its GEMM FLOPs multiply padding
# zeros, with the fill weighed by the channels each layout moves (:func:`gather_fill`: the
# 3-channel stem, fill 0.06, counts 0.67 and takes the gather layout; H200, 2026-12-22, scannet
# batch-8 step against the unweighed fill: fp16 56.8 / 58.6 vs 58.8 / 58.6 ms, fp32 165.8 vs
# 167.9; on CPU inference only a 1x1 strided conv of `synthetic_small` changes). From fill 0.8
# the gather layout beats the pair path in CPU inference (no scatter, one GEMM over K*C per
# block: the neck's level-0 3x3x3 convs, fill 0.91, 181-193 -> 153 ms, 2 threads); at fill ~0.5
# the pair path wins. Its backward on a submanifold map gathers the output gradient through the
# same table once, for the input gradient (the forward with the kernel mirrored) and the weight
# gradient (one GEMM per block with feats' own rows); other maps: the pair path's input gradient
# and a second gather of feats. It moves about 1 / fill times the gathered rows' bytes per pass (two passes
# in a training step), against ~4x per pass on the pair path, with no atomics. CUDA training
# (H200, 2026-12-20, ``bench.model_speed --config scannet --batch 8 --gather-min-fill F``): in
# fp32 from fill 0.5, the step took 226.9 ms from fill 0.5, 260.2 from 0.3 and 256.2 without it
# (peak 3768 vs 4177 MiB; `synthetic_small` batch 16: 86.4 vs 87.1 ms); in fp16, whose GEMMs
# run on tensor cores so that the zeros cost less, from fill 0.3 (the backbone's maps fill
# 0.44-0.49): 197.4 / 194.9 ms against 220.4 from fill 0.5. With the Warp row gathers (below)
# the gather layout wins from lower fills (H100, 2026-12-22, each conv of the `scannet` batch-8
# step timed in every layout, ``bench.model_forward --convs 8 --train-layouts --time-layouts``):
# fp32 forward + backward at fill 0.45 (64 channels) 5.3 vs 9.8 ms on the pairs, 0.38 2.9 vs 3.6,
# at 0.23 6.3 vs 5.8; fp16 at 0.23 3.9 vs 5.5. Hence fp32 from 0.3, 16-bit from 0.2: the step
# (``bench.model_speed --config scannet --batch 8 [--amp fp16] --gather-min-fill F``) took
# 146.8 ms in fp32 from 0.3 against 173.0 from 0.5, and 61.1 in fp16 from 0.2 against 62.5 and
# 62.7 from 0.3; at batch 16 in fp16, with PADDED_MIN_INPUT_FILL, 105.95 ms against 113.52 from
# 0.3 without it (one H100 start, 2026-12-22). CUDA inference keeps the padded
# layout (fill None). CPU training keeps the pair path, so it computes bit for bit what it did
# (the overfit test's 200 steps at lr 1e-2 turn last-bit differences into a different wall
# solution).
GATHER_MIN_FILL = {"cpu": (None, None, 0.8), "cuda": (0.3, 0.2, None)}

# Tile layout (per device type; None: never): one implicit-GEMM Warp kernel per conv direction and
# one for the weight gradient (:mod:`kernels.sparse.tile_conv`), used when the pairs fill at least
# this fraction of the rows its GEMMs multiply (``KernelMap.tile_fill``: a block of centres runs
# every offset where one of them has a partner, misses as zero rows; with the centres sorted by
# their offsets a 100k-point room at 1 cm fills 0.50 at the stem and 0.44-0.99 elsewhere; the count
# waits for the device once per map). Off on both devices: on an H100 one 64-channel conv's forward
# ran 1.3-1.6x faster than on the pairs, a 128-channel one 2-3x slower, and both networks' forwards
# slower with it (bench/README.md); on CPU, where Warp runs a block on one thread, it is 10-20x
# slower. ``bench.sparse_conv --paths tile`` and ``bench.model_speed --tile-min-fill F`` measure it.
TILE_MIN_FILL = {"cuda": None, "cpu": None}

# elements (rows x K x C_in) of one gathered block of the gather layout, per device type: on CPU a
# few MiB, so the block stays in cache between its gather and its GEMM; on CUDA few launches:
# H200, 2026-12-20, `scannet` batch-8 training step (``bench.model_speed --gather-block-elements
# N``), 2^27 against 2^25: fp16 188.4 vs 197.2 ms, and with the Warp row gathers (below) 151.0 /
# 143.0 ms; fp32 with those 227.6 vs 238.9 ms; peak 2307 vs 2184 MiB (fp16), 4014 vs 3768 (fp32)
_GATHER_BLOCK_ELEMENTS = {"cpu": 1 << 19, "cuda": 1 << 27}

# per device type, the layouts whose row gathers run the Warp kernel (``kernels.sparse.rows``)
# instead of ``index_select`` on a copy of the source with its fill row. CUDA: the gather layout's
# (CUDA training's large gathers, bound by the device): on an H200 (2026-12-20, ``bench.row_gather``)
# the kernel's 64-bit words gathered a 1M-voxel map's rows 1.6-3.4x faster than index_select
# (e.g. 64 fp16 channels 4.96 vs 16.89 ms), and with 2^27-element blocks the `scannet` batch-8 fp16
# step took 151.0 / 143.0 ms with it against 188.4 without (figures of its 2D launch). Its 1D
# launch on an H100 (2026-12-22, ``bench.row_gather``): 64 fp16 channels of 1M voxels in 2.26 ms
# against 2.51 in 2D, 16.39 with index_select (the fill-row copy included) and 2.37 for a
# contiguous copy of the same bytes. Not the padded layout's (inference's
# many small gathers, bound by the host, where a Warp launch costs more host time than
# ``index_select``: the 32-bit kernel made the H200 predict 31.6 ms against 25.6). CPU: none
# (Warp runs one thread, torch's index_select two).
WARP_GATHER_LAYOUTS = {"cuda": ("gather",), "cpu": ()}

# per device type, whether the gather layout's GEMMs run on the tensor-core kernels of
# :mod:`kernels.sparse.mma_conv` (fp16 / bf16, channels multiples of 64): the partner rows are read
# into shared memory, not gathered into a buffer for ``mm``; the forward, both gradients. H100,
# 2026-12-22, twenty-fifth session (``bench.mma_conv``, one 3x3x3 map of 1M voxels, fill 0.42 /
# 0.98, rows sorted): forward 1.4 / 1.5 ms against 3.7 / 4.0 with torch at 64 channels, 3.1 / 3.7
# against 6.9 / 7.5 at 128; the weight gradient 2.5 / 2.8 against 3.8 / 4.0 and 4.7 / 5.5 against
# 7.3 / 7.9. The `scannet` batch-16 fp16 step (``bench.model_speed --batch 16 --amp fp16 --mma
# on|off``, twenty-fourth session, one machine start, alternating): 104.56 / 103.24 ms on against
# 104.71 / 105.68 off, with the kernels as they were then (1.2-1.3x slower forward); the step's
# device time now 85.2 ms, of which these kernels 51.5 (bench/README.md). Off on CPU: the kernels
# are CUDA code.
MMA_GATHER = {"cuda": True, "cpu": False}
# whether those kernels take the outputs in ``KernelMap.out_order`` (grouped by their offsets with
# a partner, so that blocks skip the offsets none of their rows has) or in voxel order: same
# H100 runs, 128 channels at fill 0.42, forward 3.70 against 4.27 ms, weight gradient 4.64 against
# 5.05 (at fill 0.98 the same); the batch-16 step 104.56 / 103.24 against 104.15 ms
MMA_SORTED_ROWS = True
# whether the input gradient of a map that is not its own mirror (strided and transposed convs on
# the gather layout) runs on those kernels too, through the map's input-side table
# (``KernelMap.in_table``: a 2x2x2 stride-2 conv's input has one partner of 8, so its blocks of
# sorted inputs skip most offsets), else on the pair path (gather, ``mm``, ``index_add_``): H100,
# 2026-12-22, the `scannet` batch-16 fp16 step 101.69 ms against 105.01 (one pair of runs)
MMA_INPUT_SIDE = True
# Gather layout on those kernels, per device type: (convs that need a gradient, inference convs);
# None: by the rules below. 16-bit convs whose channels the kernels take (:func:`mma_conv.supports`)
# run on the gather layout once their :func:`gather_fill` reaches this, ahead of the padded rules:
# with the rows sorted (:data:`MMA_SORTED_ROWS`) a block of 128 rows multiplies only the offsets
# one of its rows has a partner at, so a low fill wastes little (a 100k-point room's 2x2x2
# stride-2 conv fills 0.20 of K x outputs and 0.89 of the blocks' rows, ``bench.model_forward
# --convs 1``). Inference takes convs centred on their outputs only (a transposed map's output
# table needs its pair count: a wait for the device). CUDA inference: None; H100, 2026-12-22,
# `scannet` fp16 (``bench.model_speed --no-train --amp fp16 --mma-min-fill 0.0 0.0``): the same
# device time per forward as the padded layout (6.13 vs 6.17 ms, torch profiler) but 291 more
# launches (the row orders' sorts, the weights' transposes) on a forward bound by its host:
# 22.3 / 22.8 ms against 14.6 / 15.1 (predict 31.9 / 34.1 against 23.8 / 24.5); with the rows in
# voxel order (``--mma-rows voxel``, no sorts; the faster kernels of later that day) still 19.6 /
# 19.6 ms against 16.6 / 15.2. Training (the batch-16 fp16 step, ``--mma-min-fill 0.0 none``
# against ``none none``, the earlier rules: a 2x2x2 stride-2 conv below fill 0.2 on the pair path,
# generative transposed convs padded; one H100 start, alternating): 109.05 / 116.33 ms against
# 109.98 / 110.67 (spconv 101.1-106.6 in the same processes), peak memory 3,901 against 4,203 MiB.
MMA_MIN_FILL = {"cuda": (0.0, None), "cpu": (None, None)}
# per device type, whether a max pool whose windows do not overlap (kernel size = stride) and
# that the padded layout does not take runs on the Warp kernels of :mod:`kernels.sparse.pooling`
# through the map's output table (CUDA training's stem pool: before, a scatter_reduce forward and
# a backward of two row gathers, an index_add_ and a division); its gradient goes to the first
# input at each max (MinkowskiEngine's rule) where torch's scatter_reduce shares it among ties.
# H200, batch-16 fp16 step, `bench.step_ab`, three rounds: 56.5-56.6 ms of device time a step
# against 59.8-60.1 off. Off on CPU (Warp runs one thread there).
WARP_MAX_POOL = {"cuda": True, "cpu": False}


def gather_fill(kernel_map: KernelMap, c_in: int, c_out: int) -> float:
    """The elements the pair path moves (a pair gathers C_in and scatters C_out) over twice those
    the gather layout gathers (K x n_out rows of C_in): the map's fill (pairs / (K x n_out)) where
    C_in = C_out, more where the inputs are narrower (the 3-channel stem: a pair moves 67
    elements, a gathered row 3)."""
    gathered = kernel_map.volume * kernel_map.n_out * c_in
    return kernel_map.n_pairs * (c_in + c_out) / (2 * gathered) if gathered else 0.0


def _layout(kernel_map: KernelMap, c_in: int, c_out: int, dtype: torch.dtype,
            needs_grad: bool) -> str:
    """"pairs", "padded", "gather" or "tile" for one conv through ``kernel_map``."""
    if kernel_map.padded is None:
        return "pairs"  # the identity map: one plain GEMM
    device_type = kernel_map.device.type
    tile_fill = TILE_MIN_FILL.get(device_type)
    if tile_fill is not None and tile_conv.supports(c_in, c_out, dtype) and kernel_map.n_centres:
        if kernel_map.tile_fill >= tile_fill:
            return "tile"
    mma_fill = MMA_MIN_FILL.get(device_type, (None, None))[0 if needs_grad else 1]
    if (mma_fill is not None and MMA_GATHER.get(device_type, False) and kernel_map.n_out
            and kernel_map.n_in and (needs_grad or kernel_map.centre_is_out)
            and mma_conv.supports(c_in, c_out, dtype, kernel_map.device)
            and (mma_fill <= 0 or gather_fill(kernel_map, c_in, c_out) >= mma_fill)):
        return "gather"
    input_fill = PADDED_MIN_INPUT_FILL.get(device_type, (None, None))[0 if needs_grad else 1]
    if input_fill is not None and not kernel_map.centre_is_out and kernel_map.n_in:
        if kernel_map.n_pairs >= input_fill * kernel_map.volume * kernel_map.n_in:
            return "padded"
    channels = max(c_in, c_out)
    fill = GATHER_MIN_FILL.get(device_type, (None, None, None))[
        (1 if dtype.itemsize == 2 else 0) if needs_grad else 2]
    if fill is not None and kernel_map.n_out and kernel_map.n_in:
        if gather_fill(kernel_map, c_in, c_out) >= fill:
            return "gather"
    limit = PADDED_MAX_ELEMENTS.get(device_type, (0, 0))[0 if needs_grad else 1]
    if limit > 0 and kernel_map.volume * kernel_map.n_centres * channels <= limit:
        return "padded"
    return "pairs"


# ---- pair path

def _blocks(counts, channels: int, device: torch.device):
    """Split offsets into consecutive groups of at most ``_BLOCK_ELEMENTS`` gathered elements.

    Yields ``(first_pair, last_pair, [(offset, start, stop), ...])`` with starts relative to
    ``first_pair``.
    """
    limit = max(1, _BLOCK_ELEMENTS.get(device.type, 1 << 24) // max(1, channels))
    group, begin, pos = [], 0, 0
    for k, n in enumerate(counts):
        if n == 0:
            continue
        if group and pos + n - begin > limit:
            yield begin, pos, group
            group, begin = [], pos
        group.append((k, pos - begin, pos + n - begin))
        pos += n
    if group:
        yield begin, pos, group


def _gather_mm_scatter(dst: torch.Tensor, src: torch.Tensor, weight: torch.Tensor,
                       src_idx: torch.Tensor, dst_idx: torch.Tensor, counts,
                       transpose: bool) -> None:
    """``dst[dst_idx] += src[src_idx] @ W[k]`` (``W[k].T`` if ``transpose``) per offset k."""
    c_out = dst.shape[1]
    for a, b, group in _blocks(counts, max(src.shape[1], c_out), src.device):
        gathered = src.index_select(0, src_idx[a:b])
        buf = torch.empty(b - a, c_out, dtype=src.dtype, device=dst.device)
        for k, s, e in group:
            torch.mm(gathered[s:e], weight[k].t() if transpose else weight[k], out=buf[s:e])
        dst.index_add_(0, dst_idx[a:b], buf.to(dst.dtype))


def _pairs_forward(feats, w, kernel_map: KernelMap, transpose: bool, bias=None) -> torch.Tensor:
    """Forward (``transpose=False``: in -> out with W) or input gradient (out -> in with W^T),
    plus ``bias`` [1, C_dst] if given; in feats' dtype, summed in :func:`sum_dtype`."""
    in_idx, out_idx, counts = kernel_map.pairs
    if transpose:
        n_dst, c_dst, src_idx, dst_idx = kernel_map.n_in, w.shape[1], out_idx, in_idx
    else:
        n_dst, c_dst, src_idx, dst_idx = kernel_map.n_out, w.shape[2], in_idx, out_idx
    acc = sum_dtype(feats.dtype)
    if kernel_map.identity is not None:
        centre = w[kernel_map.identity]
        centre = centre.t() if transpose else centre
        dst = (feats @ centre if bias is None else torch.addmm(bias, feats, centre)).to(acc)
    elif bias is None:
        dst = feats.new_zeros(n_dst, c_dst, dtype=acc)
    else:
        dst = bias.expand(n_dst, c_dst).to(acc).contiguous()
    _gather_mm_scatter(dst, feats, w, src_idx, dst_idx, counts, transpose)
    return dst.to(feats.dtype)


def _pairs_backward(feats, grad_out, w, kernel_map: KernelMap, want_input: bool, want_weight: bool):
    """(input gradient [N_in, C_in] or None, weight gradient [K, C_in, C_out] or None) in one pass
    over the pair blocks: ``grad_in[in_k] += grad_out[out_k] @ W[k].T`` and ``grad_W[k] =
    feats[in_k].T @ grad_out[out_k]``, each block's ``grad_out`` rows gathered once for both."""
    in_idx, out_idx, counts = kernel_map.pairs
    grad_in = grad_w = None
    centre = None if kernel_map.identity is None else w[kernel_map.identity]
    acc = sum_dtype(grad_out.dtype)
    if want_input:
        grad_in = ((grad_out @ centre.t()).to(acc) if centre is not None
                   else grad_out.new_zeros(kernel_map.n_in, w.shape[1], dtype=acc))
    if want_weight:
        grad_w = torch.zeros_like(w)
        if centre is not None:
            torch.mm(feats.t(), grad_out, out=grad_w[kernel_map.identity])
    for a, b, group in _blocks(counts, max(feats.shape[1], grad_out.shape[1]), feats.device):
        gathered_out = grad_out.index_select(0, out_idx[a:b])
        if want_input:
            buf = torch.empty(b - a, w.shape[1], dtype=grad_out.dtype, device=grad_out.device)
            for k, s, e in group:
                torch.mm(gathered_out[s:e], w[k].t(), out=buf[s:e])
            grad_in.index_add_(0, in_idx[a:b], buf.to(acc))
        if want_weight:
            gathered_in = feats.index_select(0, in_idx[a:b])
            for k, s, e in group:
                torch.mm(gathered_in[s:e].t(), gathered_out[s:e], out=grad_w[k])
    return (None if grad_in is None else grad_in.to(grad_out.dtype)), grad_w


# ---- one GEMM with bias and ReLU

def _relu_if(out: torch.Tensor, relu: bool) -> torch.Tensor:
    return out.relu_() if relu else out


def _one_row(bias) -> bool:
    """Whether a layout's ``bias`` is None or one row [1, C] added to every output (not an
    addend [N_out, C] of a row each: a residual with the bias)."""
    return bias is None or bias.shape[0] == 1


def _gemm(a: torch.Tensor, b: torch.Tensor, bias, relu: bool, out=None) -> torch.Tensor:
    """``a @ b`` (+ ``bias``: [1, C], or [M, C] a row each) (then ReLU when ``relu``), into
    ``out`` if given. With a [1, C] bias the ReLU runs in the GEMM's epilogue where the backend
    has one (cuBLASLt on CUDA)."""
    if bias is None:
        return _relu_if(torch.mm(a, b, out=out), relu)
    if relu:
        return torch._addmm_activation(bias.reshape(-1) if _one_row(bias) else bias, a, b, out=out)
    return torch.addmm(bias, a, b, out=out)


# ---- padded path (``KernelMap.padded``: [M, K] partner indices, misses -> a zero row)

def _warp_gathers(layout: str, src: torch.Tensor) -> bool:
    """Whether ``layout``'s row gathers from ``src`` ask for the Warp kernel (:data:`WARP_GATHER_LAYOUTS`)."""
    return layout in WARP_GATHER_LAYOUTS.get(src.device.type, ())


def _padded_gather(src: torch.Tensor, idx: torch.Tensor, miss: float = 0.0) -> torch.Tensor:
    """src [n, C] -> [M, K*C]: row m holds src[idx[m, k]] for each k (``miss`` for misses)."""
    gathered = rows.gather_rows(rows.source(src, miss, _warp_gathers("padded", src)), src.shape[0],
                                idx.reshape(-1), miss)
    return gathered.view(idx.shape[0], idx.shape[1] * src.shape[1])


def _padded_scatter(vals: torch.Tensor, idx: torch.Tensor, n_dst: int) -> torch.Tensor:
    """vals [M, K*C] -> [n_dst, C] in vals' dtype: row idx[m, k] accumulates vals[m, k*C:(k+1)*C]
    (in :func:`~kernels.sparse.tensor.sum_dtype`)."""
    c = vals.shape[1] // idx.shape[1]
    acc = sum_dtype(vals.dtype)
    out = vals.new_zeros(n_dst + 1, c, dtype=acc)
    out.index_add_(0, idx.reshape(-1), vals.reshape(-1, c).to(acc))
    return out[:n_dst].to(vals.dtype)


def _padded_forward(feats, w, kernel_map: KernelMap, bias=None, relu: bool = False) -> torch.Tensor:
    k, c_in, c_out = w.shape
    idx = kernel_map.padded
    if kernel_map.centre_is_out:
        return _gemm(_padded_gather(feats, idx), w.reshape(k * c_in, c_out), bias, relu)
    return _relu_if(_add_bias(_padded_scatter(feats @ w.permute(1, 0, 2).reshape(c_in, k * c_out),
                                              idx, kernel_map.n_out), bias), relu)


def _padded_backward(feats, grad_out, w, kernel_map: KernelMap, want_input: bool, want_weight: bool):
    """The padded layout's (input gradient or None, weight gradient or None). Centred on the
    outputs (a conv): the input gradient scatters ``grad_out @ W.T`` through the table and the
    weight gradient multiplies feats gathered through it. Centred on the inputs (a transposed
    conv): the output gradient gathered through the table once, ``G`` [M, K*C_out], serves both:
    ``grad_in = G @ W.T``, ``grad_W = feats.T @ G``."""
    k, c_in, c_out = w.shape
    idx = kernel_map.padded
    grad_in = grad_w = None
    if kernel_map.centre_is_out:
        if want_input:
            grad_in = _padded_scatter(grad_out @ w.reshape(k * c_in, c_out).t(), idx, kernel_map.n_in)
        if want_weight:
            grad_w = (_padded_gather(feats, idx).t() @ grad_out).view(k, c_in, c_out)
        return grad_in, grad_w
    gathered = _padded_gather(grad_out, idx)
    if want_input:
        grad_in = gathered @ w.permute(1, 0, 2).reshape(c_in, k * c_out).t()
    if want_weight:
        grad_w = (feats.t() @ gathered).view(c_in, k, c_out).permute(1, 0, 2)
    return grad_in, grad_w


# ---- tile layout (``KernelMap.tile``)

def _tile_conv(src: torch.Tensor, w: torch.Tensor, kernel_map: KernelMap, forward: bool) -> torch.Tensor:
    """Forward (in -> out with W) or input gradient (out -> in with W^T) on the tile kernels: a
    gather onto the map's centres, a scatter onto their partners."""
    if not forward:
        w = w.transpose(1, 2)
    n_dst = kernel_map.n_out if forward else kernel_map.n_in
    onto_centres = kernel_map.centre_is_out == forward
    run = tile_conv.gather_conv if onto_centres else tile_conv.scatter_conv
    return run(src, w, kernel_map.tile, n_dst)  # (the kernels' launch makes w contiguous)


# ---- gather layout (``KernelMap.out_table``: [n_out, K] partners, misses -> a zero row)

def _gather_blocks(src: torch.Tensor, table: torch.Tensor):
    """Blocks of ``table`` (int32 [n, K], misses -> ``len(src)``): yields ``(a, b, gathered)``
    with gathered [b - a, K*C] the partners of rows a..b-1 in one reused buffer."""
    n, k = table.shape
    c = src.shape[1]
    source = rows.source(src, warp=_warp_gathers("gather", src))
    block_rows = max(1, _GATHER_BLOCK_ELEMENTS.get(src.device.type, 1 << 19) // (k * c))
    buf = src.new_empty(min(block_rows, n) * k, c)
    for a in range(0, n, block_rows):
        b = min(n, a + block_rows)
        block = rows.gather_rows(source, src.shape[0], table[a:b].reshape(-1), out=buf[: (b - a) * k])
        yield a, b, block.view(b - a, k * c)


def _whole_word_rows(feats: torch.Tensor, w: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """``(feats [N, C'], w [K, C', C_out])`` with zero input channels appended where the gather
    layout's row gathers ask for the Warp kernel (:data:`WARP_GATHER_LAYOUTS`) but feats' rows are
    not whole 32-bit words, which the kernel needs (the 3-channel fp16 stem: 6-byte rows, padded
    to 4 channels, one 64-bit word); else feats and w themselves. The zero channels add nothing
    to any product; their copies of feats and w cost one pass over feats, where ``index_select``
    would copy feats with its fill row appended anyway. H200, 2026-12-23 (the `scannet` batch-16
    fp16 step, torch profiler, alternating in one process): 59.78 / 59.77 ms of device time a
    step against 60.11 / 60.07 without."""
    row_bytes = feats.shape[1] * feats.element_size()
    if row_bytes % 4 == 0 or feats.element_size() > 4 or not _warp_gathers("gather", feats):
        return feats, w
    pad = (4 - row_bytes % 4) // feats.element_size()
    return (torch.nn.functional.pad(feats, (0, pad)),
            torch.nn.functional.pad(w, (0, 0, 0, pad)))


def _mma(*tensors: torch.Tensor) -> bool:
    """Whether the gather layout's GEMMs on these rows run on :mod:`kernels.sparse.mma_conv`
    (:data:`MMA_GATHER`, and :func:`~kernels.sparse.mma_conv.takes`: dtype, channels, aligned rows)."""
    return MMA_GATHER.get(tensors[0].device.type, False) and mma_conv.takes(*tensors)


def _mma_rows(kernel_map: KernelMap, outputs: bool = True) -> tuple[torch.Tensor, torch.Tensor]:
    """(table, order) through which the mma kernels reach ``kernel_map``'s partners from its
    outputs (:attr:`~KernelMap.out_table`) or its inputs (:attr:`~KernelMap.in_table`), the rows
    in the order :data:`MMA_SORTED_ROWS` asks for."""
    table = kernel_map.out_table if outputs else kernel_map.in_table
    if MMA_SORTED_ROWS:
        return table, kernel_map.out_order if outputs else kernel_map.in_order
    return table, torch.arange(table.shape[0], dtype=torch.int32, device=table.device)


def _gather_mm(feats: torch.Tensor, w: torch.Tensor, kernel_map: KernelMap,
               bias=None, relu: bool = False) -> torch.Tensor:
    """``out[o] = sum_k feats[table[o, k]] @ w[k]`` (+ ``bias``, then ReLU if ``relu``) over
    blocks of output rows: each block's partners gathered into one reused buffer
    [rows, K*C_in], then one GEMM into its rows (or both in one kernel, :func:`_mma`)."""
    if _mma(feats) and w.shape[2] % mma_conv.CHANNEL_MULTIPLE == 0 and _one_row(bias):
        table, order = _mma_rows(kernel_map)
        return mma_conv.gather_gemm(feats, table, w.transpose(1, 2), order, bias, relu)
    table = kernel_map.out_table
    feats, w = _whole_word_rows(feats, w)
    w2 = w.reshape(-1, w.shape[2])
    out = feats.new_empty(table.shape[0], w.shape[2])
    for a, b, gathered in _gather_blocks(feats, table):
        _gemm(gathered, w2, bias if _one_row(bias) else bias[a:b], relu, out=out[a:b])
    return out


def _add_product(acc: torch.Tensor, a: torch.Tensor, b: torch.Tensor) -> None:
    """``acc += a @ b``; into an fp32 ``acc``, a 16-bit product is rounded once and summed in fp32."""
    if acc.dtype == a.dtype:
        acc.addmm_(a, b)
    else:
        acc += a @ b


def _gather_weight_grad(feats, grad_out, w, kernel_map: KernelMap) -> torch.Tensor:
    """``grad_W = sum over blocks of gathered.T @ grad_out[rows]``, [K, C_in, C_out], summed in
    :func:`~kernels.sparse.tensor.sum_dtype`."""
    if _mma(feats, grad_out):
        return mma_conv.weight_grad(feats, grad_out, *_mma_rows(kernel_map), gather_a=True)
    c_in = w.shape[1]
    feats, w = _whole_word_rows(feats, w)
    grad_w = w.new_zeros(w.shape[0] * w.shape[1], w.shape[2], dtype=sum_dtype(w.dtype))
    for a, b, gathered in _gather_blocks(feats, kernel_map.out_table):
        _add_product(grad_w, gathered.t(), grad_out[a:b])
    return grad_w.view(w.shape)[:, :c_in]


def _gather_backward(feats, grad_out, w, kernel_map: KernelMap, want_input: bool, want_weight: bool):
    """The gather layout's (input gradient or None, weight gradient or None).

    A submanifold map is its own transpose with offset k mirrored to K-1-k (``i = o + off_k`` iff
    ``o = i + off_{K-1-k}``), so one pass over blocks of ``G[i, j] = grad_out[table[i, j]]`` (the
    output gradient gathered through the map's own table) gives both: ``grad_in[i] = sum_j G[i, j]
    @ W[K-1-j].T`` (the forward with the kernel mirrored and transposed) and ``grad_W[K-1-j] =
    sum_i feats[i].T @ G[i, j]``, which reads feats' own rows, no gather of them (on the mma
    kernels: the mirrored forward and a weight gradient that reads G's rows through the table).
    Other maps, and a weight gradient alone (one gather either way: of feats, the narrower where
    C_in < C_out): :func:`_input_grad` and :func:`_gather_weight_grad`."""
    if not kernel_map.mirrored or not want_input:
        return (_input_grad(feats, grad_out, w, kernel_map) if want_input else None,
                _gather_weight_grad(feats, grad_out, w, kernel_map) if want_weight else None)
    if _mma(feats, grad_out):  # weight_t[k] of the mirrored forward: W[K-1-k]
        table, order = _mma_rows(kernel_map)
        grad_w = None
        if want_weight:
            grad_w = mma_conv.weight_grad(feats, grad_out, table, order, gather_a=False, mirror=True)
        return mma_conv.gather_gemm(grad_out, table, w, order, mirror=True), grad_w
    k, c_in, c_out = w.shape
    w_mirrored = w.flip(0).transpose(1, 2).reshape(k * c_out, c_in)
    grad_in = grad_out.new_empty(kernel_map.n_in, c_in)
    # [(K-1-k, C_out), C_in]: the transpose of feats.T @ G, whose wide [C_in, K*C_out] output timed
    # slower on CPU; summed over the blocks in sum_dtype
    grad_w_t = w.new_zeros(k * c_out, c_in, dtype=sum_dtype(w.dtype)) if want_weight else None
    for a, b, gathered in _gather_blocks(grad_out, kernel_map.out_table):
        torch.mm(gathered, w_mirrored, out=grad_in[a:b])
        if want_weight:
            _add_product(grad_w_t, gathered.t(), feats[a:b])
    grad_w = None
    if grad_w_t is not None:
        grad_w = grad_w_t.view(k, c_out, c_in).flip(0).transpose(1, 2).contiguous()
    return grad_in, grad_w


def _input_grad(feats, grad_out, w, kernel_map: KernelMap) -> torch.Tensor:
    """[N_in, C_in]: ``grad_in[i] = sum_k grad_out[in_table[i, k]] @ W[k].T``, on the mma kernels
    where :data:`MMA_INPUT_SIDE` and :func:`_mma` allow (their ``weight_t[k]`` is ``W[k]``), else
    on the pair path."""
    if MMA_INPUT_SIDE and _mma(feats, grad_out):
        table, order = _mma_rows(kernel_map, outputs=False)
        return mma_conv.gather_gemm(grad_out, table, w, order)
    return _pairs_forward(grad_out, w, kernel_map, transpose=True)


def _tile_weight_grad(feats, grad_out, w, kernel_map: KernelMap) -> torch.Tensor:
    return tile_conv.weight_grad(feats, grad_out, kernel_map.tile, kernel_map.centre_is_out)


def _add_bias(out: torch.Tensor, bias) -> torch.Tensor:
    return out if bias is None else out.add_(bias)


def _separate_backward(input_grad, weight_grad):
    """A layout's backward (see ``_LAYOUT_FUNCTIONS``) from its input-gradient function (grad_out,
    w, map) and its weight-gradient function (feats, grad_out, w, map)."""
    def backward(feats, grad_out, w, m, want_input: bool, want_weight: bool):
        return (input_grad(grad_out, w, m) if want_input else None,
                weight_grad(feats, grad_out, w, m) if want_weight else None)
    return backward


# per layout: forward (feats, w, map, bias or None, relu) and backward (feats, grad_out, w, map,
# want_input, want_weight) -> (input gradient or None, weight gradient or None)
_LAYOUT_FUNCTIONS = {
    "pairs": (lambda feats, w, m, bias, relu: _relu_if(_pairs_forward(feats, w, m, False, bias), relu),
              _pairs_backward),
    "padded": (_padded_forward, _padded_backward),
    "gather": (_gather_mm, _gather_backward),
    "tile": (lambda feats, w, m, bias, relu: _relu_if(
        _add_bias(_tile_conv(feats, w, m, forward=True), bias), relu),
             _separate_backward(lambda grad_out, w, m: _tile_conv(grad_out, w, m, forward=False),
                                _tile_weight_grad)),
}


def _autocast_off(device_type: str):
    """A context with autocast off on ``device_type`` (a no-op context where it is off already:
    entering ``torch.autocast`` costs host time on every conv)."""
    if torch.is_autocast_enabled(device_type):
        return torch.autocast(device_type, enabled=False)
    return contextlib.nullcontext()


def _conv_forward(feats, weight, kernel_map: KernelMap, layout: str, bias=None, relu: bool = False,
                  residual=None):
    """(output [N_out, C_out] (+ ``bias`` [1, C_out], + ``residual`` [N_out, C_out], then ReLU if
    ``relu``: in the GEMM where the layout allows, the residual and bias as one addend of a row
    each), the weight in feats' dtype) of one conv, autocast off inside."""
    with _autocast_off(feats.device.type):
        w = weight.to(feats.dtype)
        if bias is not None:
            bias = bias.reshape(1, -1).to(feats.dtype)
        if residual is not None:
            residual = residual.to(feats.dtype)
            bias = residual if bias is None else residual + bias
        return _LAYOUT_FUNCTIONS[layout][0](feats, w, kernel_map, bias, relu), w


class _SparseConvFunction(torch.autograd.Function):
    """feats [N_in, C_in], weight [K, C_in, C_out] -> [N_out, C_out] through one kernel map, in
    ``layout`` (see :func:`_layout`)."""

    @staticmethod
    def forward(ctx, feats, weight, kernel_map, layout):
        out, w = _conv_forward(feats, weight, kernel_map, layout)  # (bias and ReLU run outside)
        ctx.kernel_map, ctx.layout, ctx.weight_dtype = kernel_map, layout, weight.dtype
        ctx.save_for_backward(feats, w)
        return out

    @staticmethod
    def backward(ctx, grad_out):
        feats, w = ctx.saved_tensors
        backward = _LAYOUT_FUNCTIONS[ctx.layout][1]
        grad_out = grad_out.to(feats.dtype).contiguous()
        with _autocast_off(grad_out.device.type):
            grad_feats, grad_w = backward(feats, grad_out, w, ctx.kernel_map,
                                          ctx.needs_input_grad[0], ctx.needs_input_grad[1])
        if grad_w is not None:
            grad_w = grad_w.to(ctx.weight_dtype)
        return grad_feats, grad_w, None, None


def compute_dtype(feats: torch.Tensor) -> torch.dtype:
    """The dtype a conv on ``feats`` computes in: autocast's where it is on, else feats'."""
    device_type = feats.device.type
    if torch.is_autocast_enabled(device_type):
        return torch.get_autocast_dtype(device_type)
    return feats.dtype


def _check_weight(x: SparseTensor, weight: torch.Tensor, kernel_size: int) -> None:
    if not isinstance(x, SparseTensor):
        raise TypeError(f"x must be a SparseTensor, got {type(x).__name__}")
    check_tensor("weight", weight, ndim=3, floating=True)
    volume = kernel_size ** x.dimension
    if weight.shape[0] != volume or weight.shape[1] != x.feats.shape[1]:
        raise ValueError(f"weight must have shape [{volume}, {x.feats.shape[1]}, C_out] for "
                         f"kernel size {kernel_size} on {x.feats.shape[1]} channels in "
                         f"{x.dimension}D, got {tuple(weight.shape)}")
    if weight.device != x.device:
        raise ValueError(f"weight is on {weight.device} but feats are on {x.device}")


def _check_geometry(kernel_size: int, stride: int) -> None:
    for name, v in (("kernel_size", kernel_size), ("stride", stride)):
        if isinstance(v, bool) or not isinstance(v, int) or v < 1:
            raise ValueError(f"{name} must be a positive int, got {v!r}")


def _apply(x: SparseTensor, weight: torch.Tensor, bias, kernel_map: KernelMap,
           out_key: int, relu: bool, residual: SparseTensor | None = None) -> SparseTensor:
    """The conv's output (+ bias, + ``residual``, then ReLU if ``relu``) on ``out_key``'s voxels."""
    feats = x.feats.to(compute_dtype(x.feats))
    needs_grad = torch.is_grad_enabled() and (feats.requires_grad or weight.requires_grad or (
        residual is not None and residual.feats.requires_grad))
    layout = _layout(kernel_map, weight.shape[1], weight.shape[2], feats.dtype, needs_grad)
    on_out = residual is None or (residual.manager is x.manager and residual.coord_key == out_key)
    if residual is not None and residual.feats.shape[1] != weight.shape[2]:
        raise ValueError(f"the residual has {residual.feats.shape[1]} channels, the conv's output "
                         f"{weight.shape[2]}")
    if not needs_grad and on_out:  # no graph to record: skip autograd's Function machinery (host time)
        out = _conv_forward(feats, weight, kernel_map, layout, bias, relu,
                            None if residual is None else residual.feats)[0]
        return SparseTensor._derived(out, x.manager, out_key)
    if needs_grad:
        out = _SparseConvFunction.apply(feats, weight, kernel_map, layout)
        if bias is not None:
            out = out + bias.reshape(1, -1).to(out.dtype)
    else:
        out = _conv_forward(feats, weight, kernel_map, layout, bias)[0]
    out = SparseTensor._derived(out, x.manager, out_key)
    if residual is not None:
        out = out + residual  # a union-add where the residual's voxels are others
    return out._with_feats(torch.relu(out.feats)) if relu else out


def conv(x: SparseTensor, weight: torch.Tensor, kernel_size: int, stride: int = 1,
         bias: torch.Tensor | None = None, relu: bool = False,
         residual: SparseTensor | None = None) -> SparseTensor:
    """Sparse conv (cross-correlation). stride 1: submanifold (output coords = input coords);
    stride s > 1: output coords ``floor(c / (s*ts)) * (s*ts)`` at tensor stride ``s*ts``.
    Kernel offsets are scaled by the input tensor stride ``ts``. weight: [k^D, C_in, C_out].
    ``residual``: a tensor added to the output (``+``: a union-add where its voxels differ);
    ``relu``: a ReLU after that (in inference both fused into the GEMM where the layout allows)."""
    _check_geometry(kernel_size, stride)
    _check_weight(x, weight, kernel_size)
    manager, key = x.manager, x.coord_key
    if stride == 1:
        return _apply(x, weight, bias, manager.submanifold_map(key, kernel_size), key, relu, residual)
    out_key = manager.downsample(key, stride)
    return _apply(x, weight, bias, manager.strided_map(key, out_key, kernel_size), out_key, relu,
                  residual)


def conv_transpose(x: SparseTensor, weight: torch.Tensor, kernel_size: int, stride: int = 1,
                   bias: torch.Tensor | None = None, generative: bool = False,
                   target: SparseTensor | None = None, relu: bool = False,
                   residual: SparseTensor | None = None) -> SparseTensor:
    """Sparse transposed conv to tensor stride ``ts / stride`` (``out[c + offset] += in[c] @ W``,
    offsets scaled by the output stride; the adjoint of :func:`conv` with the same geometry).

    generative=True: every offset of every input voxel becomes an output voxel (MinkowskiEngine's
    generative transposed conv), output sorted by (batch, x, y, z). Otherwise the output coords are
    ``target``'s, or the manager's default set at the output stride (the input's own
    downsampling chain); stride 1 keeps the input coords. ``residual``, ``relu`` as in
    :func:`conv`.
    """
    _check_geometry(kernel_size, stride)
    _check_weight(x, weight, kernel_size)
    if x.stride % stride:
        raise ValueError(f"tensor stride {x.stride} is not divisible by stride {stride}")
    manager, key = x.manager, x.coord_key
    if generative:
        if target is not None:
            raise ValueError("target is only used when generative=False")
        out_key, kernel_map = manager.generative(key, kernel_size, stride)
        return _apply(x, weight, bias, kernel_map, out_key, relu, residual)
    out_stride = x.stride // stride
    if target is not None:
        if not isinstance(target, SparseTensor) or target.manager is not manager \
                or target.stride != out_stride:
            raise ValueError(f"target must be a SparseTensor of the same manager at tensor stride "
                             f"{out_stride}")
        out_key = target.coord_key
    elif stride == 1:
        out_key = key
    else:
        out_key = manager.default_key(x.dimension, out_stride)
    return _apply(x, weight, bias, manager.transposed_map(key, out_key, kernel_size), out_key,
                  relu, residual)


def max_pool(x: SparseTensor, kernel_size: int, stride: int = 1) -> SparseTensor:
    """Max over the existing voxels of each window (same windows and output coords as
    :func:`conv`); an output whose window holds no voxel (only possible for kernel 1) is 0."""
    _check_geometry(kernel_size, stride)
    if not isinstance(x, SparseTensor):
        raise TypeError(f"x must be a SparseTensor, got {type(x).__name__}")
    manager, key = x.manager, x.coord_key
    if stride == 1:
        out_key, kernel_map = key, manager.submanifold_map(key, kernel_size)
    else:
        out_key = manager.downsample(key, stride)
        kernel_map = manager.strided_map(key, out_key, kernel_size)
    feats, channels = x.feats, x.feats.shape[1]
    needs_grad = torch.is_grad_enabled() and feats.requires_grad
    if _layout(kernel_map, channels, channels, feats.dtype, needs_grad) == "padded":
        out = _padded_max(feats, kernel_map)
    elif (kernel_size == stride and WARP_MAX_POOL.get(feats.device.type, False)
          and pooling.supports(feats, kernel_map.out_table)):
        out = _TableMax.apply(feats, kernel_map)
    else:
        out = _pairs_max(feats, kernel_map, windows_overlap=kernel_size > stride)
    return SparseTensor._derived(out, manager, out_key)


def _pairs_max(feats: torch.Tensor, kernel_map: KernelMap, windows_overlap: bool) -> torch.Tensor:
    """Max over each output's window from the pair lists (an empty window gives 0). Windows
    that do not overlap hold each input at most once: the inputs are reduced where they lie,
    each sent to its window's output (those in no window to a dropped extra row), without
    gathering a copy of them (:class:`_WindowMax`)."""
    in_idx, out_idx = kernel_map.all_pairs()
    channels, n_out = feats.shape[1], kernel_map.n_out
    if not windows_overlap:
        window = torch.full((kernel_map.n_in,), n_out, dtype=out_idx.dtype, device=feats.device)
        window[in_idx] = out_idx
        return _WindowMax.apply(feats, window, n_out)
    out = feats.new_zeros(n_out, channels).scatter_reduce(
        0, out_idx.unsqueeze(1).expand(-1, channels), feats.index_select(0, in_idx), "amax",
        include_self=False)
    return out


class _TableMax(torch.autograd.Function):
    """feats [N, C] -> [n_out, C]: each non-overlapping window's max through the map's output
    table (:func:`kernels.sparse.pooling.window_max`), its gradient to the input it came from."""

    @staticmethod
    def forward(ctx, feats, kernel_map):
        out, arg = pooling.window_max(feats, kernel_map.out_table)
        ctx.save_for_backward(arg)
        ctx.kernel_map, ctx.n_in = kernel_map, feats.shape[0]
        return out

    @staticmethod
    def backward(ctx, grad_out):
        (arg,) = ctx.saved_tensors
        return pooling.window_max_grad(grad_out, ctx.kernel_map.out_table, arg, ctx.n_in), None


class _WindowMax(torch.autograd.Function):
    """feats [N, C], window int64 [N] (each input's window in [0, n_out], n_out: none) ->
    [n_out, C], each window's max (0 where a window is empty). Its gradient is torch's for
    ``scatter_reduce(..., "amax")``, each window's output gradient shared evenly by the inputs
    that equal its max, but reached through row gathers of ``window`` instead of element
    gathers through a [N, C] int64 index (three of them, and a scatter, on the CUDA device)."""

    @staticmethod
    def forward(ctx, feats, window, n_out):
        channels = feats.shape[1]
        out = feats.new_zeros(n_out + 1, channels).scatter_reduce(
            0, window.unsqueeze(1).expand(-1, channels), feats, "amax", include_self=False)
        ctx.save_for_backward(feats, window, out)
        return out[:n_out]

    @staticmethod
    def backward(ctx, grad_out):
        feats, window, out = ctx.saved_tensors
        is_max = feats == out.index_select(0, window)
        # torch's count of the inputs at each max also counts the zeros the max started from
        # (``include_self=False`` or not) where the max is 0: kept, for the same gradient
        shares = (out == 0).to(grad_out.dtype).index_add_(0, window, is_max.to(grad_out.dtype))
        per_share = torch.cat([grad_out, grad_out.new_zeros(1, grad_out.shape[1])]) / shares
        return torch.where(is_max, per_share.index_select(0, window), 0.0), None, None


def _padded_max(feats: torch.Tensor, kernel_map: KernelMap) -> torch.Tensor:
    """Max over each output's window on the padded table (misses read a -inf row; an empty
    window gives 0): one gather, no pair lists (whose counts wait for the device)."""
    idx = kernel_map.padded
    gathered = _padded_gather(feats, idx, miss=-torch.inf)
    out = gathered.view(idx.shape[0], idx.shape[1], feats.shape[1]).amax(1)
    if kernel_map.volume == 1:  # a 1x1 window may hold no voxel
        out = torch.where(idx < kernel_map.n_in, out, 0.0)
    return out


def kernel_from_dense(weight: torch.Tensor, transposed: bool = False) -> torch.Tensor:
    """torch dense conv weight -> sparse kernel [k^D, C_in, C_out].

    ``weight`` is ``[C_out, C_in, k, ...]`` (``F.conv3d``/``conv2d``) or, with ``transposed``,
    ``[C_in, C_out, k, ...]`` (``F.conv_transpose3d``/``2d``). On a dense grid the sparse conv with
    the result equals ``F.conv3d`` with ``padding=k//2`` (odd k).
    """
    cin_cout = (0, 1) if transposed else (1, 0)
    spatial = tuple(range(weight.dim() - 1, 1, -1))  # (k_z, k_y, k_x): x varies fastest
    w = weight.permute(*spatial, *cin_cout)
    return w.reshape(-1, weight.shape[cin_cout[0]], weight.shape[cin_cout[1]]).contiguous()


def kernel_to_dense(kernel: torch.Tensor, dim: int, transposed: bool = False) -> torch.Tensor:
    """Inverse of :func:`kernel_from_dense`: [k^D, C_in, C_out] -> torch's dense layout."""
    k = round(kernel.shape[0] ** (1.0 / dim))
    if k ** dim != kernel.shape[0]:
        raise ValueError(f"kernel volume {kernel.shape[0]} is not a {dim}D cube")
    w = kernel.reshape(*([k] * dim), kernel.shape[1], kernel.shape[2])  # [kz, ky, kx, Cin, Cout]
    spatial = tuple(range(dim - 1, -1, -1))
    order = (dim, dim + 1) if transposed else (dim + 1, dim)
    return w.permute(*order, *spatial).contiguous()

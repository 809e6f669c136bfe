"""Points -> unique voxels with a Warp hash table (CPU and CUDA, same code).

``voxelize`` keys every point by its (batch, voxel) cell, inserts the keys into an open-addressing hash
table (``atomic_cas`` on int64 keys, linear probing) and records, per cell, the smallest point index
(which fixes the output order: voxels come in order of their first point) and the smallest priority
(which picks the representative point for ``reduce="first"``/``"random"``). No sort of the cloud is
needed for the unique step; the ``"mean"`` reduction sorts point indices by voxel on the device once
so that every voxel sums its points in a fixed order (bitwise deterministic on CPU and GPU).
"""
from __future__ import annotations

import math
from typing import Any

import torch

from .hashing import hash_slot
from .runtime import check_positive, check_same_device, check_tensor, launch, warp
from .sparse.rows import select_rows

wp = warp()

_INT32_MAX = 2**31 - 1
_EMPTY = -1


@wp.kernel
def _insert_points(keys: wp.array(dtype=wp.int64), priority: wp.array(dtype=wp.int32),
                   table_keys: wp.array(dtype=wp.int64), table_first: wp.array(dtype=wp.int32),
                   table_best: wp.array(dtype=wp.int32), slot_of: wp.array(dtype=wp.int32)):
    i = wp.tid()
    key = keys[i]
    mask = wp.int64(table_keys.shape[0] - 1)
    s = hash_slot(key, mask)
    while True:
        prev = wp.atomic_cas(table_keys, wp.int32(s), wp.int64(_EMPTY), key)
        if prev == wp.int64(_EMPTY) or prev == key:
            break
        s = (s + wp.int64(1)) & mask
    slot_of[i] = wp.int32(s)
    wp.atomic_min(table_first, wp.int32(s), i)
    wp.atomic_min(table_best, wp.int32(s), priority[i])


@wp.kernel
def _segment_mean(feats: wp.array2d(dtype=Any), order: wp.array(dtype=wp.int32),
                  offsets: wp.array(dtype=wp.int32), out: wp.array2d(dtype=Any)):
    """out[v, c] = mean of feats[order[k], c] for k in [offsets[v], offsets[v+1]), summed in order."""
    v, c = wp.tid()
    start = offsets[v]
    end = offsets[v + 1]
    acc = out.dtype(0.0)
    for k in range(start, end):
        acc += feats[order[k], c]
    out[v, c] = acc / out.dtype(end - start)


for _dtype in (wp.float32, wp.float64):
    wp.overload(_segment_mean, {"feats": wp.array2d(dtype=_dtype), "order": wp.array(dtype=wp.int32),
                                "offsets": wp.array(dtype=wp.int32), "out": wp.array2d(dtype=_dtype)})


class _VoxelMean(torch.autograd.Function):
    """Mean of point features per voxel; backward spreads grad / count back to the points."""

    @staticmethod
    def forward(ctx, feats, inverse, order, offsets, counts):
        n_vox, n_ch = counts.shape[0], feats.shape[1]
        out = feats.new_empty(n_vox, n_ch)
        work = feats.detach().contiguous()
        if work.dtype not in (torch.float32, torch.float64):
            work = work.float()
            out = out.float()
        if n_vox and n_ch:
            launch(_segment_mean, (n_vox, n_ch), [work, order, offsets, out], feats.device)
        ctx.save_for_backward(inverse, counts)
        return out.to(feats.dtype)

    @staticmethod
    def backward(ctx, grad_out):
        inverse, counts = ctx.saved_tensors
        scale = (1.0 / counts.to(grad_out.dtype)).unsqueeze(1)
        return (grad_out * scale).index_select(0, inverse), None, None, None, None


def _cell_keys(cells: torch.Tensor, lo: list[int], hi: list[int]) -> torch.Tensor:
    """Pack integer cells [N,4] ``(batch, x, y, z)`` with per-column bounds into unique
    non-negative int64 keys (mixed radix)."""
    extent = [h - l + 1 for l, h in zip(lo, hi)]
    if sum(e.bit_length() for e in extent) > 62:
        raise ValueError("points span too many voxels to be keyed in 64 bits "
                         f"(extent {extent} voxels per (batch, x, y, z)); "
                         "use a larger voxel_size or split the cloud")
    shifted = cells - torch.tensor(lo, dtype=torch.int64, device=cells.device)
    key = shifted[:, 0]
    for axis in range(1, 4):
        key = key * extent[axis] + shifted[:, axis]
    return key


def voxelize(points: torch.Tensor, voxel_size: float, features: torch.Tensor | None = None,
             batch: torch.Tensor | None = None, reduce: str = "mean",
             generator: torch.Generator | None = None, return_bounds: bool = False):
    """Quantise points into voxels of ``voxel_size`` (metres) and reduce features per voxel.

    Args:
        points: float [N,3] positions in metres.
        voxel_size: edge of a cubic voxel, metres (> 0). A point lands in ``floor(p / voxel_size)``.
        features: optional float [N,C]; if None, the point positions are reduced instead.
        batch: optional int [N] scene index of every point (several scenes in one call); default 0.
        reduce: ``"mean"`` (differentiable w.r.t. features, deterministic), ``"first"`` (the feature of
            the voxel's first point in input order) or ``"random"`` (one random point per voxel, like
            MinkowskiEngine's RANDOM_SUBSAMPLE: a random permutation of the points ranks them,
            drawn on ``generator``'s device, a CPU one giving the same voxels on any device; by
            default on the points' device by its torch generator, which ``torch.manual_seed`` seeds).
        return_bounds: also return ``(lo, hi)``, python int lists [4]: the smallest and largest
            value of each coords column (the host read of them voxelize makes anyway; for an empty
            cloud all zeros), e.g. for ``kernels.sparse.SparseTensor.from_unique``.

    Returns:
        coords int32 [M,4] ``(batch, x, y, z)`` in voxel units, ordered by each voxel's first point;
        feats [M,C] reduced features; inverse int64 [N] voxel index of every point
        (; ``(lo, hi)`` with ``return_bounds``).
    """
    check_tensor("points", points, ndim=2, last_dim=3, floating=True)
    voxel_size = check_positive("voxel_size", voxel_size)
    if reduce not in ("mean", "first", "random"):
        raise ValueError(f"reduce must be 'mean', 'first' or 'random', got {reduce!r}")
    n = points.shape[0]
    if features is not None:
        check_tensor("features", features, ndim=2, floating=True)
        if features.shape[0] != n:
            raise ValueError(f"features has {features.shape[0]} rows but points has {n}")
    if batch is not None:
        check_tensor("batch", batch, ndim=1, dtypes=(torch.int32, torch.int64))
        if batch.shape[0] != n:
            raise ValueError(f"batch has {batch.shape[0]} entries but points has {n}")
    device = check_same_device(points=points, features=features, batch=batch)
    values = points if features is None else features

    if n == 0:
        empty = (torch.empty(0, 4, dtype=torch.int32, device=device),
                 values.new_empty(0, values.shape[1]), torch.empty(0, dtype=torch.int64, device=device))
        return empty + (([0] * 4, [0] * 4),) if return_bounds else empty

    batch_col = (torch.zeros(n, 1, dtype=torch.float64, device=device) if batch is None
                 else batch.to(torch.float64)[:, None])
    cells = torch.cat([batch_col, torch.floor(points.double() / voxel_size)], dim=1)
    # one host transfer validates everything: NaN/inf propagate into the bounds
    lo, hi = torch.stack([cells.amin(0), cells.amax(0)]).cpu().tolist()
    if not all(map(math.isfinite, lo + hi)):
        raise ValueError("points contains NaN or infinite values")
    if lo[0] < 0:
        raise ValueError("batch indices must be non-negative")
    if max(map(abs, lo[1:] + hi[1:])) > _INT32_MAX:
        raise ValueError("voxel coordinates overflow int32: points are too far from the origin "
                         "for this voxel_size")
    cells = cells.to(torch.int64)
    keys = _cell_keys(cells, [int(v) for v in lo], [int(v) for v in hi])

    if reduce == "random":  # drawn on the generator's device: the points' by default
        priority = torch.randperm(n, generator=generator,
                                  device=device if generator is None else generator.device)
        priority = priority.to(device, torch.int32)
    else:
        priority = torch.arange(n, dtype=torch.int32, device=device)
    capacity = 1 << max(4, (2 * n - 1).bit_length())
    table_keys = torch.full((capacity,), _EMPTY, dtype=torch.int64, device=device)
    table_first = torch.full((capacity,), _INT32_MAX, dtype=torch.int32, device=device)
    table_best = torch.full((capacity,), _INT32_MAX, dtype=torch.int32, device=device)
    slot_of = torch.empty(n, dtype=torch.int32, device=device)
    launch(_insert_points, n, [keys, priority, table_keys, table_first, table_best, slot_of], device)

    slot_of = slot_of.long()
    point_index = torch.arange(n, dtype=torch.int32, device=device)
    leaders = torch.nonzero(table_first.index_select(0, slot_of) == point_index).squeeze(1)
    n_vox = leaders.shape[0]
    rank = torch.empty(capacity, dtype=torch.int64, device=device)
    rank[slot_of.index_select(0, leaders)] = torch.arange(n_vox, device=device)
    inverse = rank.index_select(0, slot_of)
    coords = select_rows(cells.to(torch.int32), leaders)

    if reduce == "mean":
        counts = torch.bincount(inverse, minlength=n_vox)
        order = torch.argsort(inverse, stable=True).to(torch.int32)
        offsets = torch.zeros(n_vox + 1, dtype=torch.int32, device=device)
        offsets[1:] = torch.cumsum(counts, 0)
        feats = _VoxelMean.apply(values, inverse, order, offsets, counts)
    else:
        best_priority = table_best.index_select(0, slot_of.index_select(0, leaders))
        if reduce == "first":
            chosen = best_priority.long()
        else:
            is_best = priority == table_best.index_select(0, slot_of)
            chosen_points = torch.nonzero(is_best).squeeze(1)
            chosen = torch.empty(n_vox, dtype=torch.int64, device=device)
            chosen[inverse.index_select(0, chosen_points)] = chosen_points
        feats = values.index_select(0, chosen)
    if return_bounds:
        return coords, feats, inverse, ([int(v) for v in lo], [int(v) for v in hi])
    return coords, feats, inverse

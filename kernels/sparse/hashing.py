"""Warp kernels for sparse coordinates: int64 key packing and an open-addressing hash table.

A coordinate row ``(batch, x[, y[, z]])`` (int32) is packed into one int64 key:
``batch << 51 | (x + 2^16) << 34 | (y + 2^16) << 17 | (z + 2^16)`` (a 2D row has z = 0), so
spatial coordinates must lie in ``[-65536, 65535]`` and the batch index in ``[0, 4095]``.
A row outside that range packs to -2 and is never found. The table is linear probing over a
power-of-two capacity (at least twice the number of keys), slots claimed with ``atomic_cas``;
empty slots hold -1. Every kernel runs on CPU and CUDA.
"""
from __future__ import annotations

import functools

import torch
import warp as wp  # kernels are only defined here; runtime.launch initialises Warp on first use

from ..hashing import hash_slot
from ..runtime import launch

wp.set_module_options({"enable_backward": False})  # integer kernels: no adjoints to compile

COORD_MIN = -(1 << 16)
COORD_MAX = (1 << 16) - 1
BATCH_MAX = (1 << 12) - 1
_EMPTY = -1


@wp.func
def _column(coords: wp.array2d(dtype=wp.int32), row: wp.int32, col: wp.int32) -> wp.int32:
    """coords[row, col], 0 for a spatial column the rows do not have (2D: z; 1D: y, z)."""
    if coords.shape[1] > col:
        return coords[row, col]
    return wp.int32(0)


@wp.func
def _pack(coords: wp.array2d(dtype=wp.int32), row: wp.int32, dx: wp.int32, dy: wp.int32,
          dz: wp.int32) -> wp.int64:
    return _key(coords[row, 0], coords[row, 1] + dx, _column(coords, row, 2) + dy,
                _column(coords, row, 3) + dz)


@wp.func
def _floor_to(v: wp.int32, step: wp.int32) -> wp.int32:
    """``floor(v / step) * step`` (integer division truncates towards zero)."""
    q = v / step
    if q * step > v:
        q = q - 1
    return q * step


@wp.func
def _key(batch: wp.int32, cx: wp.int32, cy: wp.int32, cz: wp.int32) -> wp.int64:
    off = wp.int64(65536)
    b = wp.int64(batch)
    x = wp.int64(cx) + off
    y = wp.int64(cy) + off
    z = wp.int64(cz) + off
    limit = wp.int64(131071)
    if x < wp.int64(0) or x > limit or y < wp.int64(0) or y > limit or z < wp.int64(0) or z > limit:
        return wp.int64(-2)  # outside the key layout: matches nothing
    return (b << wp.int64(51)) | (x << wp.int64(34)) | (y << wp.int64(17)) | z


@wp.kernel
def _insert(coords: wp.array2d(dtype=wp.int32), keys: wp.array(dtype=wp.int64),
            vals: wp.array(dtype=wp.int32), duplicates: wp.array(dtype=wp.int32)):
    i = wp.tid()
    mask = wp.int64(keys.shape[0] - 1)
    key = _pack(coords, i, 0, 0, 0)
    s = hash_slot(key, mask)
    while True:
        prev = wp.atomic_cas(keys, wp.int32(s), wp.int64(-1), key)
        if prev == wp.int64(-1):
            vals[wp.int32(s)] = i
            break
        if prev == key:
            wp.atomic_add(duplicates, 0, 1)
            break
        s = (s + wp.int64(1)) & mask


@wp.kernel
def _lookup(centres: wp.array2d(dtype=wp.int32), offsets: wp.array2d(dtype=wp.int32),
            keys: wp.array(dtype=wp.int64), vals: wp.array(dtype=wp.int32), miss: wp.int32,
            out: wp.array2d(dtype=wp.int32)):
    m, k = wp.tid()
    mask = wp.int64(keys.shape[0] - 1)
    dy = wp.int32(0)
    dz = wp.int32(0)
    if offsets.shape[1] > 1:
        dy = offsets[k, 1]
    if offsets.shape[1] > 2:
        dz = offsets[k, 2]
    key = _pack(centres, m, offsets[k, 0], dy, dz)
    s = hash_slot(key, mask)
    result = miss
    while key != wp.int64(-2):
        cur = keys[wp.int32(s)]
        if cur == key:
            result = vals[wp.int32(s)]
            break
        if cur == wp.int64(-1):
            break
        s = (s + wp.int64(1)) & mask
    out[m, k] = result


@wp.kernel
def _pack_rows(coords: wp.array2d(dtype=wp.int32), step: wp.int32, out: wp.array(dtype=wp.int64)):
    i = wp.tid()
    out[i] = _key(coords[i, 0], _floor_to(coords[i, 1], step), _floor_to(_column(coords, i, 2), step),
                  _floor_to(_column(coords, i, 3), step))


@wp.kernel
def _unpack_rows(keys: wp.array(dtype=wp.int64), out: wp.array2d(dtype=wp.int32)):
    i = wp.tid()
    key = keys[i]
    field = wp.int64(0x1FFFF)
    out[i, 0] = wp.int32(key >> wp.int64(51))
    out[i, 1] = wp.int32(((key >> wp.int64(34)) & field) - wp.int64(65536))
    if out.shape[1] > 2:
        out[i, 2] = wp.int32(((key >> wp.int64(17)) & field) - wp.int64(65536))
    if out.shape[1] > 3:
        out[i, 3] = wp.int32((key & field) - wp.int64(65536))


def coordinate_bounds(lo: list, hi: list, margin: int = 0) -> tuple[int, int]:
    """Spatial ``(lo, hi)`` of coordinate rows from their per-column minima ``lo`` and maxima
    ``hi`` (python ints, batch column first), after checking that the rows fit the key layout with
    ``margin`` voxels spare on each side for kernel offsets (``ValueError`` otherwise)."""
    if lo[0] < 0 or hi[0] > BATCH_MAX:
        raise ValueError(f"coords: batch index must lie in [0, {BATCH_MAX}], got [{lo[0]}, {hi[0]}]")
    if min(lo[1:]) < COORD_MIN + margin or max(hi[1:]) > COORD_MAX - margin:
        raise ValueError(f"coords: spatial coordinates must lie in [{COORD_MIN + margin}, "
                         f"{COORD_MAX - margin}], got [{min(lo[1:])}, {max(hi[1:])}]")
    return min(lo[1:]), max(hi[1:])


def check_coordinate_range(coords: torch.Tensor, margin: int = 0) -> tuple[int, int]:
    """:func:`coordinate_bounds` of ``coords`` (int32 [N, 1+D]; one read-back); (0, 0) for no rows."""
    if coords.shape[0] == 0:
        return 0, 0
    lo, hi = torch.stack([coords.amin(0), coords.amax(0)]).tolist()
    return coordinate_bounds(lo, hi, margin)


def pack(coords: torch.Tensor, step: int = 1) -> torch.Tensor:
    """int32 [N, 1+D] coordinate rows -> int64 [N] keys (same order) of the rows with their
    spatial columns floored to multiples of ``step`` (``floor(c / step) * step``); a row that
    leaves the key layout so packs to -2."""
    out = torch.empty(coords.shape[0], dtype=torch.int64, device=coords.device)
    if coords.shape[0]:
        launch(_pack_rows, coords.shape[0], [coords, int(step), out], coords.device)
    return out


def unpack(keys: torch.Tensor, ncols: int) -> torch.Tensor:
    """int64 [N] keys -> int32 [N, ncols] coordinate rows (inverse of :func:`pack`)."""
    out = torch.empty(keys.shape[0], ncols, dtype=torch.int32, device=keys.device)
    if keys.shape[0]:
        launch(_unpack_rows, keys.shape[0], [keys, out], keys.device)
    return out


@functools.lru_cache(maxsize=None)
def _unread_counter(device: torch.device) -> torch.Tensor:
    """An int32 [1] counter the insert kernel may add to and nobody reads (tables without
    ``count_duplicates``: unique rows never add to it)."""
    return torch.zeros(1, dtype=torch.int32, device=device)


class HashTable:
    """Hash table of the rows of ``coords`` (int32 [N, 1+D], unique rows): key -> row index.

    Building it does not wait for the device; with ``count_duplicates`` (for coordinates from
    outside), ``duplicates`` (int32 [1], on the device) counts the rows whose key was already in
    the table (a repeated row keeps its first index), which :meth:`check_unique` checks; else it
    is None (rows unique by construction: one launch less)."""

    def __init__(self, coords: torch.Tensor, count_duplicates: bool = True):
        n = coords.shape[0]
        capacity = 1 << max(4, (2 * n - 1).bit_length())
        device = coords.device
        self.keys = torch.full((capacity,), _EMPTY, dtype=torch.int64, device=device)
        # a slot's value is read only once its key matched, i.e. after its insert wrote it
        self.vals = torch.empty(capacity, dtype=torch.int32, device=device)
        self.ncols = coords.shape[1]
        self.duplicates = (torch.zeros(1, dtype=torch.int32, device=device) if count_duplicates
                           else None)
        if n:
            counter = self.duplicates if count_duplicates else _unread_counter(device)
            launch(_insert, n, [coords, self.keys, self.vals, counter], device)

    def check_unique(self, duplicates: int | None = None) -> None:
        """Raise ``ValueError`` if the coords held repeated rows; ``duplicates``: the count
        already read back from :attr:`duplicates` (else one read-back)."""
        if self.duplicates is None:
            raise RuntimeError("this table was built without count_duplicates")
        if duplicates is None:
            duplicates = int(self.duplicates.item())
        if duplicates:
            raise ValueError(f"coords contain {duplicates} duplicate rows; voxelize (merge "
                             "duplicates) first")

    def lookup(self, centres: torch.Tensor, offsets: torch.Tensor, miss: int = -1) -> torch.Tensor:
        """Row index of ``centres[m] + offsets[k]`` for every pair, ``miss`` where absent.

        centres: int32 [M, 1+D]; offsets: int32 [K, D] (spatial only). Returns int32 [M, K].
        """
        if centres.shape[1] != self.ncols:
            raise ValueError(f"centres have {centres.shape[1]} columns, the table {self.ncols}")
        out = torch.empty(centres.shape[0], offsets.shape[0], dtype=torch.int32,
                          device=centres.device)
        if out.numel():
            launch(_lookup, (centres.shape[0], offsets.shape[0]),
                   [centres, offsets, self.keys, self.vals, int(miss), out], centres.device)
        return out

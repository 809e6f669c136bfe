"""Sparse, block-hashed TSDF fusion of depth + colour frames with Warp (CPU and CUDA, same code).

The volume is a set of ``block_size^3`` voxel blocks stored in a pool and found through an
open-addressing hash table keyed by integer block coordinates (``atomic_cas`` on int64 keys, linear
probing). Each batch of up to 32 frames (``integrate`` is a batch of one, ``integrate_frames``
takes many)

1. walks, for every valid pixel, the blocks that the ray segment ``depth +- sdf_trunc`` crosses
   (a 3D DDA in block units), inserts them into the table (new blocks get the next pool index) and
   sets the frame's bit in the block's frame mask;
2. grows the table (rehash) or the pool when they are full, so memory follows the observed surface,
   not the scene's bounding box;
3. updates every voxel of the touched blocks with each frame that touched its block, in frame
   order: the voxel is projected into the image (nearest pixel), ``sdf = depth - z`` (projective,
   along the optical axis, Open3D's rule), voxels with ``sdf < -sdf_trunc`` are left alone, and
   ``tsdf = min(1, sdf / sdf_trunc)`` and the pixel's colour enter a running average with weight 1
   per observation. The result is the same as fusing the frames one by one.

Voxel ``(i, j, k)`` (integer voxel coordinates, block ``b`` holds ``b * block_size + [0, block_size)``)
sits at ``(i, j, k) * voxel_size`` in world coordinates (metres). Every voxel is written by exactly
one thread per batch, so the result is deterministic and the same on CPU and CUDA up to float
rounding.
"""
from __future__ import annotations

import math
import warnings

import numpy as np
import torch

from .runtime import check_positive, check_tensor, launch, small_matrix, warp
from .hashing import hash_slot

wp = warp()
wp.set_module_options({"enable_backward": False})

__all__ = ["TSDFVolume"]

_EMPTY = -1
_KEY_BITS = 21                      # bits per block coordinate in a packed key
_KEY_OFFSET = 1 << (_KEY_BITS - 1)  # block coordinates must lie in [-2^20, 2^20)
_MAX_PROBE = 128                    # linear-probing steps before an insert reports "table full"
_MAX_LOAD = 0.5                     # table is grown once more than this fraction of slots is used
_INITIAL_BLOCKS = 1024
FRAMES_PER_BATCH = 32               # integrate_frames: one bit a frame in a block's int32 mask
# pixels per allocation thread (tile x tile): on CPU (Warp runs one thread) a tile shares a small
# cache of inserted blocks (48 -> 32 ms a 640x480 frame); on CUDA one pixel a thread keeps occupancy
_ALLOC_TILE = {"cpu": 4, "cuda": 1}


# ----------------------------------------------------------------------------------------------
# hash table of blocks


@wp.func
def _pack_block(bx: int, by: int, bz: int) -> wp.int64:
    """Non-negative int64 key of block coordinates in [-2^20, 2^20)."""
    return ((wp.int64(bx + _KEY_OFFSET) << wp.int64(42)) | (wp.int64(by + _KEY_OFFSET) << wp.int64(21))
            | wp.int64(bz + _KEY_OFFSET))


@wp.func
def _unpack_block(key: wp.int64) -> wp.vec3i:
    m = wp.int64((1 << _KEY_BITS) - 1)
    return wp.vec3i(int((key >> wp.int64(42)) & m) - _KEY_OFFSET,
                    int((key >> wp.int64(21)) & m) - _KEY_OFFSET,
                    int(key & m) - _KEY_OFFSET)


@wp.func
def _claim_slot(keys: wp.array(dtype=wp.int64), key: wp.int64):
    """Find or insert ``key``; returns (slot or -1 when the probe limit is hit, 1 if newly inserted)."""
    mask = wp.int64(keys.shape[0] - 1)
    s = hash_slot(key, mask)
    slot = int(-1)
    fresh = int(0)
    for _probe in range(_MAX_PROBE):
        prev = wp.atomic_cas(keys, int(s), wp.int64(_EMPTY), key)
        if prev == wp.int64(_EMPTY) or prev == key:
            slot = int(s)
            if prev == wp.int64(_EMPTY):
                fresh = 1
            break
        s = (s + wp.int64(1)) & mask
    return slot, fresh


@wp.func
def _find_block(keys: wp.array(dtype=wp.int64), vals: wp.array(dtype=wp.int32), key: wp.int64) -> int:
    """Pool index of the block ``key``, or -1 when it is not in the table."""
    mask = wp.int64(keys.shape[0] - 1)
    s = hash_slot(key, mask)
    found = int(-1)
    for _probe in range(keys.shape[0]):
        k = keys[int(s)]
        if k == key:
            found = vals[int(s)]
            break
        if k == wp.int64(_EMPTY):
            break
        s = (s + wp.int64(1)) & mask
    return found


@wp.func
def _touch_block(key: wp.int64, keys: wp.array(dtype=wp.int64), vals: wp.array(dtype=wp.int32),
                 slot_frames: wp.array(dtype=wp.int32), frame_bit: wp.int32,
                 counter: wp.array(dtype=wp.int32), overflow: wp.array(dtype=wp.int32)):
    slot, fresh = _claim_slot(keys, key)
    if slot < 0:
        overflow[0] = 1
    else:
        if fresh == 1:
            vals[slot] = wp.atomic_add(counter, 0, 1)
        wp.atomic_or(slot_frames, slot, frame_bit)


@wp.func
def _pose_point(poses: wp.array3d(dtype=wp.float32), f: int, p: wp.vec3) -> wp.vec3:
    """poses[f] (a [4,4] rigid transform) applied to the point p."""
    q = wp.vec3(0.0, 0.0, 0.0)
    for r in range(3):
        q[r] = poses[f, r, 0] * p[0] + poses[f, r, 1] * p[1] + poses[f, r, 2] * p[2] + poses[f, r, 3]
    return q


@wp.kernel
def _allocate_blocks(depth: wp.array3d(dtype=wp.float32), cam2world: wp.array3d(dtype=wp.float32),
                     intrinsics: wp.array2d(dtype=wp.float32), depth_trunc: float, sdf_trunc: float,
                     block_len: float, keys: wp.array(dtype=wp.int64), vals: wp.array(dtype=wp.int32),
                     slot_frames: wp.array(dtype=wp.int32), counter: wp.array(dtype=wp.int32),
                     overflow: wp.array(dtype=wp.int32), tile: int):
    """Insert every block crossed by a pixel's ray segment [d - trunc, d + trunc] (3D DDA) and set
    bit f of the block's slot_frames for frame f of the batch.

    One thread walks the pixels of a tile x tile tile of one frame; neighbouring pixels cross mostly
    the same blocks, so the last 4 blocks it inserted are remembered and not looked up again.
    """
    f, tile_row, tile_col = wp.tid()
    fx = intrinsics[f, 0]
    fy = intrinsics[f, 1]
    cx = intrinsics[f, 2]
    cy = intrinsics[f, 3]
    frame_bit = wp.int32(1) << wp.int32(f)
    c0 = wp.int64(_EMPTY)
    c1 = wp.int64(_EMPTY)
    c2 = wp.int64(_EMPTY)
    c3 = wp.int64(_EMPTY)
    for i in range(tile * tile):
        row = tile_row * tile + i // tile
        col = tile_col * tile + i % tile
        if row >= depth.shape[1] or col >= depth.shape[2]:
            continue
        d = depth[f, row, col]
        if not (d > 0.0 and d <= depth_trunc):
            continue
        ray = wp.vec3((float(col) - cx) / fx, (float(row) - cy) / fy, 1.0)
        z0 = wp.max(d - sdf_trunc, 1.0e-3)
        p0 = _pose_point(cam2world, f, ray * z0) / block_len
        p1 = _pose_point(cam2world, f, ray * (d + sdf_trunc)) / block_len
        b = wp.vec3i(int(wp.floor(p0[0])), int(wp.floor(p0[1])), int(wp.floor(p0[2])))
        e = wp.vec3i(int(wp.floor(p1[0])), int(wp.floor(p1[1])), int(wp.floor(p1[2])))
        n_steps = wp.abs(e[0] - b[0]) + wp.abs(e[1] - b[1]) + wp.abs(e[2] - b[2])
        seg = p1 - p0
        step = wp.vec3i(0, 0, 0)
        t_max = wp.vec3(1.0e30, 1.0e30, 1.0e30)
        t_delta = wp.vec3(1.0e30, 1.0e30, 1.0e30)
        for a in range(3):
            if seg[a] > 0.0:
                step[a] = 1
                t_max[a] = (float(b[a] + 1) - p0[a]) / seg[a]
                t_delta[a] = 1.0 / seg[a]
            elif seg[a] < 0.0:
                step[a] = -1
                t_max[a] = (float(b[a]) - p0[a]) / seg[a]
                t_delta[a] = -1.0 / seg[a]
        for _k in range(n_steps + 1):
            key = _pack_block(b[0], b[1], b[2])
            if key != c0 and key != c1 and key != c2 and key != c3:
                _touch_block(key, keys, vals, slot_frames, frame_bit, counter, overflow)
                c3 = c2
                c2 = c1
                c1 = c0
                c0 = key
            a = int(0)
            if t_max[1] < t_max[a]:
                a = 1
            if t_max[2] < t_max[a]:
                a = 2
            b[a] = b[a] + step[a]
            t_max[a] = t_max[a] + t_delta[a]


@wp.kernel
def _rehash(old_keys: wp.array(dtype=wp.int64), old_vals: wp.array(dtype=wp.int32),
            old_frames: wp.array(dtype=wp.int32), keys: wp.array(dtype=wp.int64),
            vals: wp.array(dtype=wp.int32), slot_frames: wp.array(dtype=wp.int32),
            overflow: wp.array(dtype=wp.int32)):
    i = wp.tid()
    key = old_keys[i]
    if key != wp.int64(_EMPTY):
        slot, _fresh = _claim_slot(keys, key)
        if slot < 0:
            overflow[0] = 1
        else:
            vals[slot] = old_vals[i]
            slot_frames[slot] = old_frames[i]


# ----------------------------------------------------------------------------------------------
# voxel update and surface extraction


@wp.func
def _local_coords(local: int, block_size: int) -> wp.vec3i:
    """(x, y, z) inside a block of storage offset ``local`` (x fastest)."""
    return wp.vec3i(local % block_size, (local // block_size) % block_size,
                    local // (block_size * block_size))


@wp.func
def _voxel_of(slots: wp.array(dtype=wp.int32), keys: wp.array(dtype=wp.int64), t: int, block_size: int):
    """Integer voxel coordinates and local index of thread ``t`` over ``slots`` x block_size^3."""
    n3 = block_size * block_size * block_size
    a = t // n3
    local = t - a * n3
    v = _unpack_block(keys[slots[a]]) * block_size + _local_coords(local, block_size)
    return v, local


@wp.kernel
def _integrate_voxels(slots: wp.array(dtype=wp.int32), keys: wp.array(dtype=wp.int64),
                      vals: wp.array(dtype=wp.int32), slot_frames: wp.array(dtype=wp.int32),
                      depth: wp.array3d(dtype=wp.float32), color: wp.array4d(dtype=wp.uint8),
                      world2cam: wp.array3d(dtype=wp.float32), intrinsics: wp.array2d(dtype=wp.float32),
                      depth_trunc: float, sdf_trunc: float, voxel_size: float, block_size: int,
                      tsdf: wp.array(dtype=wp.float32), weight: wp.array(dtype=wp.float32),
                      rgb: wp.array2d(dtype=wp.float32)):
    """One thread a voxel: the frames of the batch whose rays touched its block, in order."""
    t = wp.tid()
    n3 = block_size * block_size * block_size
    blk = vals[slots[t // n3]]
    if blk < 0 or (blk + 1) * n3 > tsdf.shape[0]:
        return
    frames = slot_frames[slots[t // n3]]
    v, local = _voxel_of(slots, keys, t, block_size)
    idx = blk * n3 + local
    world = wp.vec3(float(v[0]), float(v[1]), float(v[2])) * voxel_size
    for f in range(depth.shape[0]):
        if (frames >> wp.int32(f)) & wp.int32(1) == wp.int32(0):
            continue
        pc = _pose_point(world2cam, f, world)
        z = pc[2]
        if z <= 0.0:
            continue
        u = intrinsics[f, 0] * pc[0] / z + intrinsics[f, 2]
        r = intrinsics[f, 1] * pc[1] / z + intrinsics[f, 3]
        if u < -0.5 or r < -0.5 or u >= float(depth.shape[2]) - 0.5 or r >= float(depth.shape[1]) - 0.5:
            continue
        col = int(wp.floor(u + 0.5))
        row = int(wp.floor(r + 0.5))
        d = depth[f, row, col]
        if not (d > 0.0 and d <= depth_trunc):
            continue
        sdf = d - z
        if sdf < -sdf_trunc:
            continue
        fval = wp.min(1.0, sdf / sdf_trunc)
        w = weight[idx]
        nw = w + 1.0
        tsdf[idx] = (tsdf[idx] * w + fval) / nw
        for c in range(3):
            rgb[idx, c] = (rgb[idx, c] * w + float(color[f, row, col, c])) / nw
        weight[idx] = nw


@wp.func
def _neighbour(slots: wp.array(dtype=wp.int32), keys: wp.array(dtype=wp.int64),
               vals: wp.array(dtype=wp.int32), t: int, axis: int, block_size: int, n_pool: int) -> int:
    """Pool storage index of the voxel one step along +axis from thread ``t``'s voxel, or -1."""
    n3 = block_size * block_size * block_size
    a = t // n3
    local = t - a * n3
    lv = _local_coords(local, block_size)
    blk = vals[slots[a]]
    lv[axis] = lv[axis] + 1
    if lv[axis] == block_size:  # the neighbour is in the next block along axis
        b = _unpack_block(keys[slots[a]])
        b[axis] = b[axis] + 1
        blk = _find_block(keys, vals, _pack_block(b[0], b[1], b[2]))
        lv[axis] = 0
    if blk < 0 or blk >= n_pool:
        return -1
    return blk * n3 + lv[0] + block_size * (lv[1] + block_size * lv[2])


@wp.func
def _is_crossing(f0: float, w0: float, f1: float, w1: float, weight_threshold: float) -> bool:
    return (w0 >= weight_threshold and w1 >= weight_threshold and wp.abs(f0) < 1.0
            and wp.abs(f1) < 1.0 and (f0 < 0.0) != (f1 < 0.0))


@wp.kernel
def _mark_crossings(slots: wp.array(dtype=wp.int32), keys: wp.array(dtype=wp.int64),
                    vals: wp.array(dtype=wp.int32), block_size: int, tsdf: wp.array(dtype=wp.float32),
                    weight: wp.array(dtype=wp.float32), weight_threshold: float,
                    mask: wp.array2d(dtype=wp.int8)):
    """mask[t, axis] = 1 where the edge from voxel t to its +axis neighbour crosses zero."""
    t = wp.tid()
    n3 = block_size * block_size * block_size
    n_pool = tsdf.shape[0] // n3
    idx = vals[slots[t // n3]] * n3 + t % n3
    for axis in range(3):
        j = _neighbour(slots, keys, vals, t, axis, block_size, n_pool)
        if j >= 0:
            if _is_crossing(tsdf[idx], weight[idx], tsdf[j], weight[j], weight_threshold):
                mask[t, axis] = wp.int8(1)


@wp.kernel
def _crossing_points(edges: wp.array2d(dtype=wp.int64), slots: wp.array(dtype=wp.int32),
                     keys: wp.array(dtype=wp.int64), vals: wp.array(dtype=wp.int32), block_size: int,
                     voxel_size: float, tsdf: wp.array(dtype=wp.float32),
                     rgb: wp.array2d(dtype=wp.float32), xyz_out: wp.array2d(dtype=wp.float32),
                     rgb_out: wp.array2d(dtype=wp.uint8)):
    """Linear zero crossing of edge (voxel, axis) and the interpolated colour."""
    e = wp.tid()
    t = int(edges[e, 0])
    axis = int(edges[e, 1])
    n3 = block_size * block_size * block_size
    idx = vals[slots[t // n3]] * n3 + t % n3
    j = _neighbour(slots, keys, vals, t, axis, block_size, tsdf.shape[0] // n3)
    f0 = tsdf[idx]
    mu = f0 / (f0 - tsdf[j])
    v, _local = _voxel_of(slots, keys, t, block_size)
    p = wp.vec3(float(v[0]), float(v[1]), float(v[2]))
    p[axis] = p[axis] + mu
    for c in range(3):
        xyz_out[e, c] = p[c] * voxel_size
        col = rgb[idx, c] + mu * (rgb[j, c] - rgb[idx, c])
        rgb_out[e, c] = wp.uint8(int(wp.clamp(wp.floor(col + 0.5), 0.0, 255.0)))


# ----------------------------------------------------------------------------------------------
# Python side


def _host_array(value) -> np.ndarray:
    """A torch tensor (any device) or array-like as a numpy array on the host."""
    return value.detach().cpu().numpy() if isinstance(value, torch.Tensor) else np.asarray(value)


def _as_tensor(name: str, value, device: torch.device) -> torch.Tensor:
    """numpy -> torch on ``device``; a torch tensor must already be there (nothing is moved)."""
    if isinstance(value, np.ndarray):
        return torch.from_numpy(np.ascontiguousarray(value)).to(device)
    if isinstance(value, torch.Tensor):
        if value.device != device:
            raise ValueError(f"{name} is on device {value.device} but the volume is on {device}; "
                             "move it there (nothing is moved behind your back)")
        return value
    raise TypeError(f"{name} must be a torch.Tensor or numpy array, got {type(value).__name__}")


class TSDFVolume:
    """Sparse TSDF volume with colour, fused from posed RGB-D frames.

    Args:
        voxel_size: voxel edge in metres (TUN3D: 0.025).
        sdf_trunc: truncation distance in metres (TUN3D: 0.1).
        device: where the volume lives; frames given as torch tensors must be on it.
        block_size: voxels per block edge (blocks hold ``block_size^3`` voxels).
        max_blocks: hard cap on stored blocks (None: grow without bound). Blocks beyond the cap
            are dropped with a warning, so their surface is missing from the output.

    Example::

        vol = TSDFVolume(0.025, 0.1, "cuda")
        for depth, color, pose in frames:        # [H,W] metres, [H,W,3] uint8, [4,4] cam2world
            vol.integrate(depth, color, K, pose, depth_trunc=3.0)
        xyz, rgb = vol.extract_points()          # float32 [N,3] metres, uint8 [N,3]

    ``vol.integrate_frames(depths, colors, K, poses)`` ([F,H,W], [F,H,W,3], [3,3] or [F,3,3],
    [F,4,4]) fuses the same frames with fewer launches and host round trips.

    A surface mesh is not extracted (no marching cubes here); use the points.
    """

    def __init__(self, voxel_size: float, sdf_trunc: float, device: torch.device | str = "cpu",
                 block_size: int = 8, max_blocks: int | None = None):
        self.voxel_size = check_positive("voxel_size", voxel_size)
        self.sdf_trunc = check_positive("sdf_trunc", sdf_trunc)
        if (not isinstance(block_size, (int, np.integer)) or isinstance(block_size, bool)
                or not 1 <= block_size <= 64):
            raise ValueError(f"block_size must be an int in [1, 64], got {block_size!r}")
        if max_blocks is not None and (not isinstance(max_blocks, (int, np.integer)) or max_blocks < 1):
            raise ValueError(f"max_blocks must be None or a positive int, got {max_blocks!r}")
        self.device = torch.device(device)
        if self.device.type == "cuda" and self.device.index is None:
            self.device = torch.device("cuda", torch.cuda.current_device())
        self.block_size = int(block_size)
        self.max_blocks = None if max_blocks is None else int(max_blocks)
        self._n3 = self.block_size ** 3
        self._dropped_warned = False
        self._counter = torch.zeros(1, dtype=torch.int32, device=self.device)
        self._overflow = torch.zeros(1, dtype=torch.int32, device=self.device)
        pool = _INITIAL_BLOCKS if self.max_blocks is None else min(_INITIAL_BLOCKS, self.max_blocks)
        self._new_table(1 << (4 * pool - 1).bit_length())
        self._new_pool(pool)

    # -- storage ---------------------------------------------------------------------------------

    def _new_table(self, capacity: int) -> None:
        self._keys = torch.full((capacity,), _EMPTY, dtype=torch.int64, device=self.device)
        self._vals = torch.full((capacity,), _EMPTY, dtype=torch.int32, device=self.device)
        self._slot_frames = torch.zeros(capacity, dtype=torch.int32, device=self.device)  # frame bits

    def _new_pool(self, n_blocks: int) -> None:
        n = n_blocks * self._n3
        self._tsdf = torch.zeros(n, dtype=torch.float32, device=self.device)
        self._weight = torch.zeros(n, dtype=torch.float32, device=self.device)
        self._rgb = torch.zeros(n, 3, dtype=torch.float32, device=self.device)

    def _grow_table(self) -> None:
        old = (self._keys, self._vals, self._slot_frames)
        capacity = 2 * old[0].shape[0]
        while True:
            self._new_table(capacity)
            self._overflow.zero_()
            launch(_rehash, old[0].shape[0], [*old, self._keys, self._vals, self._slot_frames,
                                             self._overflow], self.device)
            if not int(self._overflow.item()):
                return
            capacity *= 2

    def _grow_pool(self, needed: int) -> None:
        target = max(needed, 2 * self.pool_blocks)
        if self.max_blocks is not None:
            target = min(target, self.max_blocks)
        extra = (target - self.pool_blocks) * self._n3
        if extra <= 0:
            return
        self._tsdf = torch.cat([self._tsdf, self._tsdf.new_zeros(extra)])
        self._weight = torch.cat([self._weight, self._weight.new_zeros(extra)])
        self._rgb = torch.cat([self._rgb, self._rgb.new_zeros(extra, 3)])

    @property
    def pool_blocks(self) -> int:
        """Blocks the voxel pool can hold now (it grows on demand)."""
        return self._tsdf.shape[0] // self._n3

    @property
    def num_blocks(self) -> int:
        """Blocks allocated so far (stored ones; see ``max_blocks``)."""
        return min(int(self._counter.item()), self.pool_blocks)

    @property
    def nbytes(self) -> int:
        """Bytes held on the device: voxel pool (tsdf, weight, rgb: 20 B a voxel) and hash table."""
        return sum(t.numel() * t.element_size() for t in
                   (self._tsdf, self._weight, self._rgb, self._keys, self._vals, self._slot_frames))

    def block_coords(self) -> torch.Tensor:
        """int32 [B,3] coordinates (in blocks) of the stored blocks, sorted lexicographically."""
        slots = self._stored_slots()
        k = self._keys.index_select(0, slots)
        m = (1 << _KEY_BITS) - 1
        return torch.stack([((k >> 42) & m), ((k >> 21) & m), (k & m)], 1).to(torch.int32) - _KEY_OFFSET

    def voxels(self) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        """Observed voxels (weight > 0), in stored-block order.

        Returns:
            coords int32 [M,3] voxel coordinates (position = coords * voxel_size, metres),
            tsdf float32 [M] in [-1, 1], weight float32 [M] (observations), rgb float32 [M,3] 0-255.
        """
        slots = self._stored_slots().long()
        bs = self.block_size
        r = torch.arange(bs, device=self.device)
        local = torch.stack(torch.meshgrid(r, r, r, indexing="ij")[::-1], -1).reshape(-1, 3)
        coords = (self.block_coords()[:, None, :] * bs + local[None]).reshape(-1, 3).to(torch.int32)
        rows = (self._vals.index_select(0, slots).long()[:, None] * self._n3
                + torch.arange(self._n3, device=self.device)[None]).reshape(-1)
        weight = self._weight.index_select(0, rows)
        keep = torch.nonzero(weight > 0).squeeze(1)
        rows = rows.index_select(0, keep)
        return (coords.index_select(0, keep), self._tsdf.index_select(0, rows),
                weight.index_select(0, keep), self._rgb.index_select(0, rows))

    def _stored_slots(self) -> torch.Tensor:
        """int32 slots of stored blocks, ordered by key (x, then y, then z): a deterministic order."""
        used = (self._keys != _EMPTY) & (self._vals >= 0) & (self._vals < self.pool_blocks)
        slots = torch.nonzero(used).squeeze(1)
        order = torch.argsort(self._keys.index_select(0, slots))
        return slots.index_select(0, order).to(torch.int32)

    # -- integration -----------------------------------------------------------------------------

    def integrate(self, depth, color, K, cam2world, depth_trunc: float = 3.0) -> None:
        """Fuse one frame.

        Args:
            depth: float [H,W] depth along the optical axis in metres; 0, NaN and inf are invalid,
                and so is anything beyond ``depth_trunc``.
            color: uint8 [H,W,3] RGB registered to the depth image.
            K: [3,3] pinhole intrinsics of the depth image (pixel centres at integer coordinates).
            cam2world: [4,4] rigid camera-to-world pose (camera: x right, y down, z forward).
            depth_trunc: metres; farther depth is ignored.
        Tensors are torch (on the volume's device) or numpy; K and cam2world may be on any device.
        """
        depth = _as_tensor("depth", depth, self.device)
        color = _as_tensor("color", color, self.device)
        check_tensor("depth", depth, ndim=2, floating=True)
        check_tensor("color", color, ndim=3, last_dim=3, dtypes=(torch.uint8,))
        self.integrate_frames(depth[None], color[None], K, small_matrix("cam2world", cam2world, (4, 4))[None],
                              depth_trunc)

    def integrate_frames(self, depths, colors, K, cam2world, depth_trunc: float = 3.0) -> None:
        """Fuse F frames of one size, in order: the same volume as F ``integrate`` calls, with one
        allocation and one integration launch and two host round trips per 32 frames (instead of
        per frame).

        Args:
            depths: float [F,H,W] metres (as ``integrate``); colors: uint8 [F,H,W,3].
            K: [3,3] for every frame or [F,3,3]; cam2world: [F,4,4]; depth_trunc: metres.
        """
        depths = _as_tensor("depths", depths, self.device)
        colors = _as_tensor("colors", colors, self.device)
        check_tensor("depths", depths, ndim=3, floating=True)
        check_tensor("colors", colors, ndim=4, last_dim=3, dtypes=(torch.uint8,))
        if tuple(colors.shape[:3]) != tuple(depths.shape):
            raise ValueError(f"colors are {tuple(colors.shape[:3])} (frames, rows, columns) but depths "
                             f"are {tuple(depths.shape)}")
        depth_trunc = check_positive("depth_trunc", depth_trunc)
        n_frames, height, width = depths.shape
        K, cam2world = _host_array(K), _host_array(cam2world)
        Ks = [small_matrix("K", k, (3, 3)) for k in (K if K.ndim == 3 else [K] * n_frames)]
        if cam2world.ndim != 3 or len(cam2world) != n_frames or len(Ks) != n_frames:
            raise ValueError(f"{n_frames} frames need cam2world [{n_frames},4,4] and K [3,3] or "
                             f"[{n_frames},3,3], got {cam2world.shape} and {K.shape}")
        poses = [small_matrix("cam2world", c, (4, 4)) for c in cam2world]
        for k, pose in zip(Ks, poses):
            self._check_camera(k, pose, (height, width), depth_trunc)
        if depths.numel() == 0:
            return
        depths = depths.to(torch.float32).contiguous()
        colors = colors.contiguous()
        intr = torch.tensor([[k[0, 0], k[1, 1], k[0, 2], k[1, 2]] for k in Ks], dtype=torch.float32,
                            device=self.device)
        c2w = torch.tensor(np.stack(poses), dtype=torch.float32, device=self.device)
        w2c = torch.tensor(np.linalg.inv(np.stack(poses)), dtype=torch.float32, device=self.device)
        for a in range(0, n_frames, FRAMES_PER_BATCH):
            b = a + FRAMES_PER_BATCH
            self._fuse(depths[a:b], colors[a:b], intr[a:b], c2w[a:b], w2c[a:b], depth_trunc)

    def _check_camera(self, K: np.ndarray, pose: np.ndarray, image_shape, depth_trunc: float) -> None:
        if K[0, 0] <= 0 or K[1, 1] <= 0 or K[0, 1] != 0 or K[1, 0] != 0 or not np.allclose(K[2], [0, 0, 1]):
            raise ValueError(f"K must be [[fx,0,cx],[0,fy,cy],[0,0,1]] with fx, fy > 0, got {K.tolist()}")
        rot = pose[:3, :3]
        if not np.allclose(pose[3], [0, 0, 0, 1]) or not np.allclose(rot.T @ rot, np.eye(3), atol=1e-3) \
                or np.linalg.det(rot) < 0:
            raise ValueError("cam2world must be a rigid transform (orthonormal rotation, det +1, "
                             "last row [0,0,0,1])")
        block_len = self.voxel_size * self.block_size
        reach = np.abs(pose[:3, 3]).max() + (depth_trunc + self.sdf_trunc) * max(
            1.0, math.hypot(max(K[0, 2], image_shape[1] - K[0, 2]) / K[0, 0],
                            max(K[1, 2], image_shape[0] - K[1, 2]) / K[1, 1], 1.0))
        if reach / block_len >= _KEY_OFFSET - 2:
            raise ValueError(f"the frame reaches {reach:.3g} m from the origin, beyond the volume's "
                             f"range of {(_KEY_OFFSET - 2) * block_len:.3g} m for this voxel size")

    def _fuse(self, depths, colors, intr, c2w, w2c, depth_trunc: float) -> None:
        """Allocate the blocks that up to 32 frames touch, then update their voxels frame by frame."""
        block_len = self.voxel_size * self.block_size
        tile = _ALLOC_TILE[self.device.type]
        grid = (depths.shape[0], -(-depths.shape[1] // tile), -(-depths.shape[2] // tile))
        self._slot_frames.zero_()
        while True:
            self._overflow.zero_()
            launch(_allocate_blocks, grid,
                   [depths, c2w, intr, depth_trunc, self.sdf_trunc, block_len, self._keys, self._vals,
                    self._slot_frames, self._counter, self._overflow, tile], self.device)
            n_alloc, overflow = self._counter_and_overflow()
            if not overflow:
                break
            self._grow_table()
        if n_alloc > _MAX_LOAD * self._keys.shape[0]:
            self._grow_table()
        if n_alloc > self.pool_blocks:
            self._grow_pool(n_alloc)
            if n_alloc > self.pool_blocks and not self._dropped_warned:
                warnings.warn(f"TSDFVolume is full (max_blocks={self.max_blocks}): "
                              f"{n_alloc - self.pool_blocks} blocks are dropped", RuntimeWarning)
                self._dropped_warned = True
        slots = torch.nonzero(self._slot_frames).squeeze(1).to(torch.int32)
        if slots.numel():
            launch(_integrate_voxels, slots.numel() * self._n3,
                   [slots, self._keys, self._vals, self._slot_frames, depths, colors, w2c, intr,
                    depth_trunc, self.sdf_trunc, self.voxel_size, self.block_size, self._tsdf,
                    self._weight, self._rgb], self.device)

    def _counter_and_overflow(self) -> tuple[int, bool]:
        both = torch.cat([self._counter, self._overflow]).tolist()
        return both[0], bool(both[1])

    # -- extraction ------------------------------------------------------------------------------

    def extract_points(self, weight_threshold: float = 1.0) -> tuple[torch.Tensor, torch.Tensor]:
        """Surface points: linear zero crossings of the tsdf along the x, y and z voxel edges.

        An edge counts when both voxels have ``weight >= weight_threshold`` (observations), both
        tsdf values are below truncation (``|tsdf| < 1``) and their signs differ.

        Returns:
            xyz float32 [N,3] metres and rgb uint8 [N,3] (colour interpolated along the edge), on
            the volume's device, ordered by block coordinates, voxel, then axis (deterministic).
        """
        weight_threshold = float(weight_threshold)
        if not math.isfinite(weight_threshold):
            raise ValueError(f"weight_threshold must be finite, got {weight_threshold}")
        slots = self._stored_slots()
        n_vox = slots.numel() * self._n3
        xyz = torch.empty(0, 3, dtype=torch.float32, device=self.device)
        rgb = torch.empty(0, 3, dtype=torch.uint8, device=self.device)
        if n_vox == 0:
            return xyz, rgb
        mask = torch.zeros(n_vox, 3, dtype=torch.int8, device=self.device)
        launch(_mark_crossings, n_vox, [slots, self._keys, self._vals, self.block_size, self._tsdf,
                                        self._weight, weight_threshold, mask], self.device)
        edges = torch.nonzero(mask)
        if edges.numel() == 0:
            return xyz, rgb
        xyz = torch.empty(edges.shape[0], 3, dtype=torch.float32, device=self.device)
        rgb = torch.empty(edges.shape[0], 3, dtype=torch.uint8, device=self.device)
        launch(_crossing_points, edges.shape[0],
               [edges, slots, self._keys, self._vals, self.block_size, self.voxel_size, self._tsdf,
                self._rgb, xyz, rgb], self.device)
        return xyz, rgb

    def __repr__(self) -> str:
        return (f"TSDFVolume(voxel_size={self.voxel_size}, sdf_trunc={self.sdf_trunc}, "
                f"device={self.device}, block_size={self.block_size}, blocks={self.num_blocks})")

"""Scene dicts -> one voxelized network input (``collate``)."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

import kernels
from kernels.sparse import SparseTensor
from tun3d.data.transforms import orient_walls

__all__ = ["Batch", "collate"]


@dataclass
class Batch:
    """A collated batch of B scenes.

    coords: int32 [M,4] ``(b, x, y, z)`` voxel indices (``floor(xyz / voxel_size)``);
    feats: float32 [M,3] voxel colours ``(rgb - color_mean) / 255``;
    points: B float32 [N_b,3] point positions (metres; z-quantiles and the orientation centroid);
    boxes: B float32 [G_b,6]; labels: B int64 [G_b]; walls: B float32 [W_b,4,3];
    scenes: the B input dicts (for names, dataset and classes);
    coord_bounds: ``(lo, hi)``, the smallest / largest value of each coords column (python ints,
    from the voxelization), or None if unknown;
    label_bounds: per scene ``(smallest, largest)`` label (python ints; None for a scene without
    labels), from the host labels, or None if unknown (see :func:`label_bounds`);
    network_input: the input tensor with its kernel maps built (``TUN3D.prepare``), or None.
    """
    coords: torch.Tensor
    feats: torch.Tensor
    points: list
    boxes: list
    labels: list
    walls: list
    scenes: list
    voxel_size: float
    coord_bounds: tuple | None = None
    label_bounds: list | None = None
    network_input: SparseTensor | None = None

    def __len__(self):
        return len(self.points)

    @property
    def device(self) -> torch.device:
        return self.coords.device

    def sparse_tensor(self) -> SparseTensor:
        """The network input (feats at coords); with ``coord_bounds`` its range is checked on the
        host (the voxelization made the rows unique) instead of in a device read-back."""
        if self.coord_bounds is None:
            return SparseTensor(self.feats, self.coords)
        return SparseTensor.from_unique(self.feats, self.coords, *self.coord_bounds)


def label_bounds(labels: list) -> list:
    """Per scene ``(smallest, largest)`` of int [G_b] labels as python ints, None for a scene
    without labels (one read-back for device tensors, none on the host)."""
    extremes = iter(torch.stack([torch.stack(torch.aminmax(t)) for t in labels if t.numel()]).tolist()
                    if any(t.numel() for t in labels) else ())
    return [tuple(next(extremes)) if t.numel() else None for t in labels]


def _host_tensor(value, dtype, shape_tail):
    if value is None:
        return torch.zeros((0,) + shape_tail, dtype=dtype)
    return torch.as_tensor(value).to(device="cpu", dtype=dtype).reshape((-1,) + shape_tail)


def to_device(parts: list, dtype: torch.dtype, device: torch.device) -> torch.Tensor:
    """Tensors [n_i, ...] of one shape tail (host or ``device``) -> one fresh [sum n_i, ...]
    ``dtype`` tensor on ``device``, filled part by part (a host-side concatenation would make a
    fresh host buffer each call: 16 scenes of 100k points, 38 MB, ~9.4k page faults and 14 ms on
    the CPU box). Host parts bound for a GPU go through one pinned buffer, which torch's caching
    host allocator reuses, and one asynchronous copy: a copy of pageable memory waits for the
    device."""
    sizes = [len(p) for p in parts]
    out = torch.empty((sum(sizes),) + tuple(parts[0].shape[1:]), dtype=dtype, device=device)
    staged = device.type == "cuda" and all(p.device.type == "cpu" for p in parts)
    fill = torch.empty(out.shape, dtype=dtype, pin_memory=True) if staged else out
    for dst, part in zip(fill.split(sizes), parts):
        dst.copy_(part)
    if staged:
        out.copy_(fill, non_blocking=True)
    return out


def small_to_device(values: np.ndarray, device: torch.device) -> torch.Tensor:
    """A small host array as a tensor on ``device``, with no wait for the device (:func:`to_device`)."""
    tensor = torch.from_numpy(np.ascontiguousarray(values))
    return to_device([tensor], tensor.dtype, torch.device(device))


def _each_to_device(parts: list, device: torch.device) -> list:
    """Host tensors [n_i, ...] of one dtype -> the same on ``device`` (one copy, :func:`to_device`)."""
    return list(to_device(parts, parts[0].dtype, device).split([len(p) for p in parts]))


def _oriented(walls: list, points: list) -> list:
    """Each scene's host walls float32 [W_b,4,3] put in the orientation convention around its
    points' x-y mean (``orient_walls``): the means of the whole batch computed where the points
    are and read back at once, the walls of every scene oriented in one call."""
    counts = [len(w) for w in walls]
    if not any(counts):
        return walls
    centres = torch.stack([p[:, :2].mean(0) for p in points]).cpu().numpy()  # [B,2]
    oriented = orient_walls(torch.cat(walls).numpy(), np.repeat(centres, counts, axis=0))
    return list(torch.from_numpy(oriented).split(counts))


def _as_scene_list(scenes) -> list:
    """A list of scene dicts, or ``tun3d.data.collate``'s dict of per-scene lists -> list of dicts."""
    if isinstance(scenes, dict):
        lists = {k: v for k, v in scenes.items() if isinstance(v, (list, tuple))}
        n = len(lists.get("points", ()))
        return [{k: v[i] for k, v in lists.items() if len(v) == n} for i in range(n)]
    return list(scenes)


def collate(scenes, voxel_size: float, color_mean: float = 0.0, reduce: str = "first",
            device: torch.device | str = "cpu", generator: torch.Generator | None = None) -> Batch:
    """Voxelize scenes into a ``Batch``: a list of scene dicts (the project's convention) or the
    dict of per-scene lists made by ``tun3d.data.collate``.

    ``points`` [N,6] xyzrgb with rgb in 0-255 (a torch tensor or numpy array). One feature vector
    per voxel: ``reduce="first"`` (deterministic) or ``"random"`` (one random point's colour, like
    MinkowskiEngine's default RANDOM_SUBSAMPLE, used in training). Missing "boxes"/"labels"/"walls"
    are empty. Walls are put in the orientation convention (``tun3d.data.transforms.orient_walls``
    around the points' x-y mean), as the reference's LayoutOrientation at the end of its pipeline.
    """
    scenes = _as_scene_list(scenes)
    if not scenes:
        raise ValueError("collate needs at least one scene")
    device = torch.device(device)
    clouds, sizes, boxes, labels, walls = [], [], [], [], []
    for b, scene in enumerate(scenes):
        pts = torch.as_tensor(scene["points"])
        if pts.dim() != 2 or pts.shape[1] < 6:
            raise ValueError(f"scene {b} ({scene.get('name', '?')}): points must be [N,6] xyzrgb, "
                             f"got {tuple(pts.shape)}")
        if pts.shape[0] == 0:
            raise ValueError(f"scene {b} ({scene.get('name', '?')}) has no points")
        clouds.append(pts[:, :6])
        sizes.append(pts.shape[0])
        boxes.append(_host_tensor(scene.get("boxes"), torch.float32, (6,)))
        labels.append(_host_tensor(scene.get("labels"), torch.int64, ()))
        walls.append(_host_tensor(scene.get("walls"), torch.float32, (4, 3)))
        if boxes[-1].shape[0] != labels[-1].shape[0]:
            raise ValueError(f"scene {b}: {boxes[-1].shape[0]} boxes but {labels[-1].shape[0]} labels")
    bounds_of_labels = label_bounds(labels)
    points_all = to_device(clouds, torch.float32, device)
    xyz = points_all[:, :3].contiguous()
    rgb = (points_all[:, 3:6] - color_mean) / 255.0
    points = list(xyz.split(sizes))
    boxes, labels = (_each_to_device(parts, device) for parts in (boxes, labels))
    batch = torch.cat([torch.full((n,), b, dtype=torch.int64, device=device) for b, n in enumerate(sizes)])
    coords, feats, _, bounds = kernels.voxelize(xyz, voxel_size, features=rgb, batch=batch,
                                                reduce=reduce, generator=generator,
                                                return_bounds=True)
    # after the voxelization: the centres' read-back then waits for little more than its own
    walls = _each_to_device(_oriented(walls, points), device)
    return Batch(coords, feats, points, boxes, labels, walls, list(scenes), float(voxel_size),
                 bounds, bounds_of_labels)

"""Scene dicts -> one voxelized network input (``collate``)."""
from __future__ import annotations

from dataclasses import dataclass

import torch

import kernels
from tun3d.data.transforms import orient_walls

__all__ = ["Batch", "collate"]


@dataclass
class Batch:
    """A collated batch of B scenes.

    coords: int32 [M,4] ``(b, x, y, z)`` voxel indices (``floor(xyz / voxel_size)``);
    feats: float32 [M,3] voxel colours ``(rgb - color_mean) / 255``;
    points: B float32 [N_b,3] point positions (metres; z-quantiles and the orientation centroid);
    boxes: B float32 [G_b,6]; labels: B int64 [G_b]; walls: B float32 [W_b,4,3];
    scenes: the B input dicts (for names, dataset and classes).
    """
    coords: torch.Tensor
    feats: torch.Tensor
    points: list
    boxes: list
    labels: list
    walls: list
    scenes: list
    voxel_size: float

    def __len__(self):
        return len(self.points)

    @property
    def device(self) -> torch.device:
        return self.coords.device


def _tensor(value, dtype, device, shape_tail):
    if value is None:
        return torch.zeros((0,) + shape_tail, dtype=dtype, device=device)
    return torch.as_tensor(value).to(device=device, dtype=dtype).reshape((-1,) + shape_tail)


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
    xyz, rgb, batch, points = [], [], [], []
    boxes, labels, walls = [], [], []
    for b, scene in enumerate(scenes):
        pts = torch.as_tensor(scene["points"], device=device).float()
        if pts.dim() != 2 or pts.shape[1] < 6:
            raise ValueError(f"scene {b} ({scene.get('name', '?')}): points must be [N,6] xyzrgb, "
                             f"got {tuple(pts.shape)}")
        if pts.shape[0] == 0:
            raise ValueError(f"scene {b} ({scene.get('name', '?')}) has no points")
        xyz.append(pts[:, :3])
        rgb.append((pts[:, 3:6] - color_mean) / 255.0)
        batch.append(torch.full((pts.shape[0],), b, dtype=torch.int64, device=device))
        points.append(pts[:, :3].contiguous())
        boxes.append(_tensor(scene.get("boxes"), torch.float32, device, (6,)))
        labels.append(_tensor(scene.get("labels"), torch.int64, device, ()))
        scene_walls = _tensor(scene.get("walls"), torch.float32, "cpu", (4, 3))
        if scene_walls.shape[0]:
            scene_walls = orient_walls(scene_walls.numpy(), pts[:, :2].mean(0).cpu().numpy())
        walls.append(_tensor(scene_walls, torch.float32, device, (4, 3)))
        if boxes[-1].shape[0] != labels[-1].shape[0]:
            raise ValueError(f"scene {b}: {boxes[-1].shape[0]} boxes but {labels[-1].shape[0]} labels")
    coords, feats, _ = kernels.voxelize(torch.cat(xyz).contiguous(), voxel_size,
                                        features=torch.cat(rgb).contiguous(),
                                        batch=torch.cat(batch), reduce=reduce, generator=generator)
    return Batch(coords, feats, points, boxes, labels, walls, list(scenes), float(voxel_size))

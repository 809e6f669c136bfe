"""Location -> ground-truth assignment (TR3D / TUN3D, without TR3D's "globally closest" condition).

Every GT object takes its ``k`` nearest allowed locations by squared centre distance: the ``k+1``
smallest distances are found and a location is kept when its distance is strictly below the
``(k+1)``-th (so ties at the boundary are dropped; with ``n <= k`` allowed locations all but the
farthest are kept, as in the reference). A location claimed by several objects goes to the one
with the nearest centre (the lower index on ties). Unclaimed locations are background.
"""
from __future__ import annotations

import torch

from .walls import wall_centres

__all__ = ["assign_nearest", "assign_boxes", "assign_walls"]


def assign_nearest(locations: torch.Tensor, centres: torch.Tensor, k: int,
                   allowed: torch.Tensor | None = None) -> torch.Tensor:
    """Assign locations to object centres.

    Args:
        locations: float [L,D] (metres).
        centres: float [G,D].
        k: locations per object.
        allowed: optional bool [L,G]; False forbids a (location, object) pair.
    Returns:
        int64 [L]: the assigned object index, or -1 for background.
    """
    if locations.dim() != 2 or centres.dim() != 2 or locations.shape[1] != centres.shape[1]:
        raise ValueError(f"locations [L,D] and centres [G,D] must agree, got "
                         f"{tuple(locations.shape)} and {tuple(centres.shape)}")
    if k < 1:
        raise ValueError(f"k must be >= 1, got {k}")
    n_loc, n_obj = locations.shape[0], centres.shape[0]
    if n_loc == 0 or n_obj == 0:
        return torch.full((n_loc,), -1, dtype=torch.int64, device=locations.device)
    dist = ((locations[:, None, :] - centres[None, :, :].to(locations)) ** 2).sum(-1)
    inf = torch.tensor(float("inf"), device=dist.device)
    if allowed is not None:
        if allowed.shape != dist.shape:
            raise ValueError(f"allowed must have shape {tuple(dist.shape)}, got {tuple(allowed.shape)}")
        dist = torch.where(allowed, dist, inf)
    kth = torch.topk(dist, min(k + 1, n_loc), dim=0, largest=False).values[-1]
    dist = torch.where(dist < kth[None, :], dist, inf)
    best, index = dist.min(dim=1)
    return torch.where(torch.isfinite(best), index, torch.full_like(index, -1))


def assign_boxes(locations: torch.Tensor, levels: torch.Tensor, boxes: torch.Tensor,
                 labels: torch.Tensor, label2level, k: int = 6) -> torch.Tensor:
    """Detection assignment: a box may use only the head level ``label2level[label]``.

    Args:
        locations: float [L,3] location positions (metres), all levels of one scene.
        levels: int [L] the level of each location (0 = 0.16 m, 1 = 0.32 m).
        boxes: float [G,6] ``(cx, cy, cz, dx, dy, dz)``.
        labels: int [G] labels in the scene's dataset class list.
        label2level: sequence or int tensor [C].
    Returns:
        int64 [L] assigned box index or -1.
    """
    if boxes.shape[0] == 0:
        return torch.full((locations.shape[0],), -1, dtype=torch.int64, device=locations.device)
    label2level = torch.as_tensor(label2level, dtype=torch.int64, device=locations.device)
    box_levels = label2level[labels.to(locations.device).long()]
    allowed = levels.to(torch.int64)[:, None] == box_levels[None, :]
    return assign_nearest(locations, boxes[:, :3].to(locations), k, allowed)


def assign_walls(locations: torch.Tensor, walls: torch.Tensor, k: int = 6) -> torch.Tensor:
    """Wall assignment on the layout grid (no level condition); the centre of a wall is the mean of
    its corners, in x-y for BEV locations [L,2] or in 3D for locations [L,3]. Returns int64 [L]."""
    return assign_nearest(locations, wall_centres(walls, locations.shape[1]).to(locations), k)

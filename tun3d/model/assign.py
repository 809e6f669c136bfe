"""Location -> ground-truth assignment (TR3D / TUN3D, without TR3D's "globally closest" condition).

Every GT object takes its ``k`` nearest allowed locations by squared centre distance: the ``k+1``
smallest distances are found and a location is kept when its distance is strictly below the
``(k+1)``-th (so ties at the boundary are dropped; with ``n <= k`` locations in the scene all but
the farthest are kept, as in the reference). A location claimed by several objects goes to the one
with the nearest centre (the lower index on ties). Unclaimed locations are background.

``assign_boxes`` / ``assign_walls`` take a whole batch: every location is measured against its own
scene's objects (laid out as [B, Gmax]), so one set of tensor ops serves all scenes with exactly the
per-scene result (objects never reach into another scene) and the host never waits for the device.
"""
from __future__ import annotations

import numpy as np
import torch
from torch.nn.utils.rnn import pad_sequence

from .batch import small_to_device
from .walls import wall_centres

__all__ = ["assign_nearest", "assign_boxes", "assign_walls"]

_INF = float("inf")


def _nearest(dist: torch.Tensor, scene: torch.Tensor, n_scenes: int, k: int) -> torch.Tensor:
    """The assignment rule on a batch's distances, with no wait for the device.

    dist: float [L,G] squared distance of each location to the G object slots of its scene, +inf
    for forbidden pairs and empty slots; scene: int64 [L]. The ``k+1``-th smallest distance of
    each column is taken over the locations of the row's scene (as if each scene were alone): each
    column sorted by distance, then stably by scene. Returns int64 [L]: the slot, or -1.
    """
    if k < 1:
        raise ValueError(f"k must be >= 1, got {k}")
    n_rows, n_obj = dist.shape
    if n_rows == 0 or n_obj == 0:
        return torch.full((n_rows,), -1, dtype=torch.int64, device=dist.device)
    order = torch.sort(dist, dim=0, stable=True).indices                              # [L,G]
    if n_scenes > 1:
        order = order.gather(0, torch.sort(scene[order], dim=0, stable=True).indices)
    counts = torch.zeros(n_scenes, dtype=torch.int64, device=dist.device).index_add_(
        0, scene, torch.ones_like(scene))
    starts = torch.cumsum(counts, 0) - counts
    kth_row = (starts + (counts.clamp(max=k + 1) - 1).clamp(min=0)).clamp(max=n_rows - 1)  # [B]
    kth = dist.gather(0, order[kth_row])                                                # [B,G]
    dist = torch.where(dist < kth[scene], dist, torch.full_like(dist, _INF))
    best, index = dist.min(dim=1)
    return torch.where(torch.isfinite(best), index, torch.full_like(index, -1))


def assign_nearest(locations: torch.Tensor, centres: torch.Tensor, k: int,
                   allowed: torch.Tensor | None = None) -> torch.Tensor:
    """Assign the locations of one scene to object centres.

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
    dist = ((locations[:, None, :] - centres[None, :, :].to(locations)) ** 2).sum(-1)
    if allowed is not None:
        if allowed.shape != dist.shape:
            raise ValueError(f"allowed must have shape {tuple(dist.shape)}, got {tuple(allowed.shape)}")
        dist = torch.where(allowed, dist, torch.full_like(dist, _INF))
    scene = torch.zeros(locations.shape[0], dtype=torch.int64, device=locations.device)
    return _nearest(dist, scene, 1, k)


def _assign_batch(locations, scene, centres: list, k: int, loc_groups=None, centre_groups=None):
    """Batched :func:`assign_nearest` with one object list per scene; a pair is allowed when it is
    in one scene (and, with groups, when ``loc_groups[l] == centre_groups[b][g]``). Each location
    is measured against the object slots of its own scene (the lists padded to the longest, the
    padding at +inf), so nothing waits for the device. Returns int64 [L]: the object's index in
    ``torch.cat(centres)``, or -1."""
    scene = scene.to(torch.int64)
    cen = pad_sequence([c.to(locations) for c in centres], batch_first=True, padding_value=_INF)
    dist = ((locations[:, None, :] - cen[scene]) ** 2).sum(-1)                          # [L,G]
    if loc_groups is not None:
        groups = pad_sequence([g.to(loc_groups) for g in centre_groups], batch_first=True)
        dist = torch.where(loc_groups[:, None] == groups[scene], dist, torch.full_like(dist, _INF))
    local = _nearest(dist, scene, len(centres), k)
    sizes = np.array([len(c) for c in centres], dtype=np.int64)
    first = small_to_device(np.cumsum(sizes) - sizes, locations.device)
    return torch.where(local >= 0, local + first[scene], local)


def assign_boxes(locations: torch.Tensor, scene: torch.Tensor, levels: torch.Tensor, boxes: list,
                 box_levels: list, k: int = 6) -> torch.Tensor:
    """Detection assignment of a batch: a box may use only locations of its scene on its head level.

    Args:
        locations: float [L,3] location positions (metres), all levels of all scenes.
        scene: int [L] the scene of each location; levels: int [L] its level (0 = 0.16 m, 1 = 0.32 m).
        boxes: B float [G_b,6] ``(cx, cy, cz, dx, dy, dz)``; box_levels: B int [G_b] the head level
            of each box (``label2level[label]``).
    Returns:
        int64 [L] index into ``torch.cat(boxes)``, or -1.
    """
    return _assign_batch(locations, scene, [b[:, :3] for b in boxes], k, levels, box_levels)


def assign_walls(locations: torch.Tensor, scene: torch.Tensor, walls: list, k: int = 6) -> torch.Tensor:
    """Wall assignment of a batch on the layout grid (no level condition): locations [L,2] (BEV) or
    [L,3], scene int [L], walls B float [W_b,4,3]; the centre of a wall is the mean of its corners.
    Returns int64 [L], an index into ``torch.cat(walls)``, or -1."""
    dim = locations.shape[1]
    return _assign_batch(locations, scene, [wall_centres(w, dim) for w in walls], k)

"""Location -> ground-truth assignment (TR3D / TUN3D, without TR3D's "globally closest" condition).

Every GT object takes its ``k`` nearest allowed locations by squared centre distance: the ``k+1``
smallest distances are found and a location is kept when its distance is strictly below the
``(k+1)``-th (so ties at the boundary are dropped; with ``n <= k`` locations in the scene all but
the farthest are kept, as in the reference). A location claimed by several objects goes to the one
with the nearest centre (the lower index on ties). Unclaimed locations are background.

``assign_boxes`` / ``assign_walls`` take a whole batch: the rows of every scene are laid out as
[B, Lmax] and the objects as [B, Gmax], so one set of tensor ops serves all scenes with exactly the
per-scene result (objects never reach into another scene); given ``Lmax`` on the host (``width``),
the host never waits for the device.
"""
from __future__ import annotations

import numpy as np
import torch
from torch.nn.utils.rnn import pad_sequence

from .batch import small_to_device
from .walls import wall_centres

__all__ = ["assign_nearest", "assign_boxes", "assign_walls"]

_INF = float("inf")


def _nearest_padded(dist: torch.Tensor, n_loc: torch.Tensor, k: int) -> torch.Tensor:
    """The assignment rule on scene-padded distances.

    dist: float [B,L,G] squared distances, +inf for forbidden pairs and padding; n_loc: int [B]
    real locations per scene (the ``k+1``-th smallest is taken over them, as if each scene were
    alone). Returns int64 [B,L]: the scene-local centre index, or -1.
    """
    if k < 1:
        raise ValueError(f"k must be >= 1, got {k}")
    n_scenes, n_rows, n_obj = dist.shape
    if n_rows == 0 or n_obj == 0:
        return torch.full((n_scenes, n_rows), -1, dtype=torch.int64, device=dist.device)
    smallest = torch.topk(dist, min(k + 1, n_rows), dim=1, largest=False).values   # [B,m,G] ascending
    which = (n_loc.clamp(max=k + 1) - 1).clamp(min=0).to(torch.int64)
    kth = smallest.gather(1, which[:, None, None].expand(n_scenes, 1, n_obj))       # [B,1,G]
    dist = torch.where(dist < kth, dist, torch.full_like(dist, _INF))
    best, index = dist.min(dim=2)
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
    n_loc = torch.full((1,), locations.shape[0], device=locations.device)
    return _nearest_padded(dist[None], n_loc, k)[0]


class _SceneRows:
    """Rows of a batch (scene id int [L]) laid out as [B, width]: ``slot`` [L] is each row's place
    in its scene, ``counts`` [B] the rows per scene. ``width``: the most rows a scene has (a host
    int), or None to read it back from the device (a wait)."""

    def __init__(self, scene: torch.Tensor, n_scenes: int, width: int | None):
        scene = scene.to(torch.int64)
        self.scene, self.n_scenes = scene, n_scenes
        self.counts = torch.zeros(n_scenes, dtype=torch.int64, device=scene.device).index_add_(
            0, scene, torch.ones_like(scene))
        order = torch.argsort(scene, stable=True)
        starts = torch.cumsum(self.counts, 0) - self.counts
        self.slot = torch.empty_like(scene)
        self.slot[order] = torch.arange(len(scene), device=scene.device) - starts[scene[order]]
        if width is None:
            width = int(self.counts.max()) if len(scene) else 0
        self.width = width

    def pad(self, values: torch.Tensor) -> torch.Tensor:
        """[L,...] -> [B,width,...], zeros where a scene has fewer rows."""
        out = values.new_zeros((self.n_scenes, self.width, *values.shape[1:]))
        out[self.scene, self.slot] = values
        return out

    def unpad(self, padded: torch.Tensor) -> torch.Tensor:
        return padded[self.scene, self.slot]


def _assign_batch(locations, scene, centres: list, k: int, width: int | None, loc_groups=None,
                  centre_groups=None):
    """Batched :func:`assign_nearest` with one object list per scene; a pair is allowed when it is
    in one scene (and, with groups, when ``loc_groups[l] == centre_groups[b][g]``). ``width``: the
    most locations a scene has (host int), else read back from the device. Returns int64 [L]: the
    object's index in ``torch.cat(centres)``, or -1."""
    rows = _SceneRows(scene, len(centres), width)
    loc = rows.pad(locations)                                                        # [B,L,D]
    cen = pad_sequence([c.to(locations) for c in centres], batch_first=True, padding_value=_INF)
    dist = ((loc[:, :, None, :] - cen[:, None, :, :]) ** 2).sum(-1)                  # [B,L,G]
    valid = (torch.arange(loc.shape[1], device=loc.device) < rows.counts[:, None])[:, :, None]
    if loc_groups is not None:
        lg = rows.pad(loc_groups.to(torch.int64))
        cg = pad_sequence([g.to(lg) for g in centre_groups], batch_first=True)
        valid = valid & (lg[:, :, None] == cg[:, None, :])
    dist = torch.where(valid, dist, torch.full_like(dist, _INF))
    local = rows.unpad(_nearest_padded(dist, rows.counts, k))
    sizes = np.array([len(c) for c in centres], dtype=np.int64)
    first = small_to_device(np.cumsum(sizes) - sizes, locations.device)
    return torch.where(local >= 0, local + first[rows.scene], local)


def assign_boxes(locations: torch.Tensor, scene: torch.Tensor, levels: torch.Tensor, boxes: list,
                 box_levels: list, k: int = 6, width: int | None = None) -> torch.Tensor:
    """Detection assignment of a batch: a box may use only locations of its scene on its head level.

    Args:
        locations: float [L,3] location positions (metres), all levels of all scenes.
        scene: int [L] the scene of each location; levels: int [L] its level (0 = 0.16 m, 1 = 0.32 m).
        boxes: B float [G_b,6] ``(cx, cy, cz, dx, dy, dz)``; box_levels: B int [G_b] the head level
            of each box (``label2level[label]``).
        width: the most locations a scene has (a host int, e.g. from the levels' ``batch_counts``),
            or None to read it back from the device (a wait).
    Returns:
        int64 [L] index into ``torch.cat(boxes)``, or -1.
    """
    return _assign_batch(locations, scene, [b[:, :3] for b in boxes], k, width, levels, box_levels)


def assign_walls(locations: torch.Tensor, scene: torch.Tensor, walls: list, k: int = 6,
                 width: int | None = None) -> torch.Tensor:
    """Wall assignment of a batch on the layout grid (no level condition): locations [L,2] (BEV) or
    [L,3], scene int [L], walls B float [W_b,4,3]; the centre of a wall is the mean of its corners;
    ``width`` as in :func:`assign_boxes`. Returns int64 [L], an index into ``torch.cat(walls)``, or
    -1."""
    dim = locations.shape[1]
    return _assign_batch(locations, scene, [wall_centres(w, dim) for w in walls], k, width)

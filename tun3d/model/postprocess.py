"""Inference decoding of one scene: detections and walls (TUN3D ``predict_by_feat``)."""
from __future__ import annotations

import math

import torch

import kernels

from .boxes import decode_boxes
from .configs import InferenceConfig
from .walls import WallParameterization

__all__ = ["postprocess_detections", "postprocess_walls", "merge_suppressed", "contained_walls",
           "walls_to_boxes"]


def postprocess_detections(locations: torch.Tensor, reg: torch.Tensor, logits: torch.Tensor,
                           cfg: InferenceConfig):
    """Boxes of one scene from the detection head's outputs (all levels concatenated).

    sigmoid -> top ``cfg.nms_pre`` locations by max class score -> for each class, the locations
    scoring ``> cfg.score_thr`` -> per-class axis-aligned BEV NMS at ``cfg.iou_thr``. A location may
    give boxes of several classes. No cap on the number of boxes.

    Args:
        locations: float [L,3] metres; reg: float [L,6] raw regression; logits: float [L,C] (the
        scene's dataset classes only).
    Returns:
        boxes float32 [K,6], scores float32 [K], labels int64 [K], by descending score.
    """
    scores = logits.float().sigmoid()
    if cfg.nms_pre > 0 and scores.shape[0] > cfg.nms_pre:
        keep = scores.max(dim=1).values.topk(cfg.nms_pre).indices
        locations, reg, scores = locations[keep], reg[keep], scores[keep]
    boxes = decode_boxes(locations.float(), reg.float())
    loc_idx, labels = torch.nonzero(scores > cfg.score_thr, as_tuple=True)
    cand_boxes, cand_scores = boxes[loc_idx], scores[loc_idx, labels]
    kept = kernels.nms_boxes(cand_boxes.contiguous(), cand_scores.contiguous(), labels,
                             cfg.iou_thr, mode="bev")
    return cand_boxes[kept], cand_scores[kept], labels[kept]


def merge_suppressed(quads: torch.Tensor, scores: torch.Tensor, kept: torch.Tensor,
                     radius: float) -> torch.Tensor:
    """Score-weighted mean quad of every wall-NMS cluster.

    A candidate belongs to the first kept quad (in ``kept``'s descending-score order) whose
    index-aligned corners are all within ``radius`` of its own: the quad that suppressed it in the
    greedy NMS (a kept quad is its own first). quads float [K,4,3], scores [K], kept int64 [k]
    -> float32 [k,4,3].
    """
    if kept.numel() == 0:
        return quads[kept]
    near = (quads[kept][:, None] - quads[None]).norm(dim=-1).amax(dim=-1) <= radius   # [k,K]
    cluster = near.int().argmax(dim=0)            # first kept within radius; every candidate has one
    weight = scores.float()
    total = torch.zeros(len(kept), 4, 3, device=quads.device).index_add_(
        0, cluster, quads.float() * weight[:, None, None])
    norm = torch.zeros(len(kept), device=quads.device).index_add_(0, cluster, weight)
    return total / norm[:, None, None]


def contained_walls(quads: torch.Tensor, min_cover: float = 0.75, max_offset: float = 0.3,
                    max_angle_deg: float = 15.0) -> torch.Tensor:
    """Which walls are pieces of a higher-scored wall (in BEV, bottom edges).

    Wall i is contained in wall j < i when their directions differ by at most ``max_angle_deg``,
    both ends of i lie within ``max_offset`` metres of j's line, and at least ``min_cover`` of i's
    length projects inside j's extent. quads float [W,4,3] by descending score -> bool [W], True
    for a wall contained in any earlier one.
    """
    ends = quads[:, :2, :2].float()                                   # [W,2,2] a, b
    start = ends[:, 0]
    length = (ends[:, 1] - start).norm(dim=1).clamp(min=1e-6)        # [W]
    along = (ends[:, 1] - start) / length[:, None]                    # [W,2] unit direction
    normal = torch.stack([-along[:, 1], along[:, 0]], dim=1)
    rel = ends[:, None] - start[None, :, None]                        # [i,j,2 ends,2]: i's ends from j's start
    offset = torch.einsum("ijed,jd->ije", rel, normal).abs().amax(dim=2)         # [i,j]
    t = torch.einsum("ijed,jd->ije", rel, along)                                  # [i,j,2]
    lo, hi = t.amin(dim=2), t.amax(dim=2)
    cover = (torch.minimum(hi, length[None]) - lo.clamp(min=0)).clamp(min=0) / (hi - lo).clamp(min=1e-6)
    parallel = (along @ along.T).abs() >= math.cos(math.radians(max_angle_deg))
    earlier = torch.ones_like(parallel).tril(diagonal=-1)             # j < i
    return ((cover >= min_cover) & (offset <= max_offset) & parallel & earlier).any(dim=1)


def walls_to_boxes(quads: torch.Tensor, thickness: float) -> torch.Tensor:
    """Axis-aligned boxes [W,6] around wall quads [W,4,3]; x and y extents are at least
    ``thickness`` metres (Structured3D's second wall NMS)."""
    lo, hi = quads.min(dim=1).values, quads.max(dim=1).values
    size = hi - lo
    size[:, :2] = size[:, :2].clamp(min=thickness)
    return torch.cat([0.5 * (lo + hi), size], dim=1)


def postprocess_walls(locations: torch.Tensor, raw: torch.Tensor, logits: torch.Tensor,
                      param: WallParameterization, cfg: InferenceConfig):
    """Walls of one scene from the layout head's outputs.

    sigmoid -> top ``cfg.nms_pre_layout`` -> ``> cfg.score_thr_layout`` (``> cfg.score_thr_long_wall``
    for walls of at least ``cfg.long_wall`` metres, when that is > 0) -> greedy corner NMS
    (``kernels.nms_walls``, radius ``cfg.nms_radius``) -> with ``cfg.wall_merge``, cluster means
    (:func:`merge_suppressed`) -> with ``cfg.drop_contained``, walls that are pieces of a
    higher-scored wall dropped (:func:`contained_walls`) -> if ``cfg.iou_thr_layout`` is set,
    3D-IoU NMS of the walls' thickened boxes.

    Args:
        locations: float [M,D] layout locations (metres); raw: float [M,n] raw wall regression;
        logits: float [M] or [M,1].
    Returns:
        walls float32 [W,4,3] ``[a_bottom, b_bottom, a_top, b_top]``, scores float32 [W], descending.
    """
    scores = logits.float().reshape(-1).sigmoid()
    quads = param.decode_raw(raw.float(), locations.float())
    if cfg.nms_pre_layout > 0 and scores.shape[0] > cfg.nms_pre_layout:
        keep = scores.topk(cfg.nms_pre_layout).indices
        quads, scores = quads[keep], scores[keep]
    threshold = torch.full_like(scores, cfg.score_thr_layout)
    if cfg.long_wall > 0:
        length = (quads[:, 1, :2] - quads[:, 0, :2]).norm(dim=1)
        threshold = torch.where(length >= cfg.long_wall, cfg.score_thr_long_wall, threshold)
    keep = (scores > threshold).nonzero().squeeze(1)  # one host wait for both selections
    quads, scores = quads.index_select(0, keep), scores.index_select(0, keep)
    kept = kernels.nms_walls(quads, scores, cfg.nms_radius)
    merged = merge_suppressed(quads, scores, kept, cfg.nms_radius) if cfg.wall_merge else quads[kept]
    quads, scores = merged, scores[kept]
    if cfg.drop_contained and quads.shape[0]:
        keep = ~contained_walls(quads)
        quads, scores = quads[keep], scores[keep]
    if cfg.iou_thr_layout is not None and quads.shape[0]:
        kept = kernels.nms_boxes(walls_to_boxes(quads, cfg.wall_box_thickness), scores, None,
                                 cfg.iou_thr_layout, mode="3d")
        quads, scores = quads[kept], scores[kept]
    return quads, scores

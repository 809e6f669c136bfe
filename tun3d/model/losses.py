"""TUN3D losses: sigmoid focal, axis-aligned DIoU, wall L1, and how they are reduced over a batch.

Reduction (the released code's ``loss_by_feat``): every sample's terms are first multiplied by its
dataset's weights, then

- ``cls_bbox_loss``   = sum of focal terms over all locations, classes and samples / #box positives;
- ``bbox_loss``       = mean over all positive locations of the batch of ``1 - DIoU``;
- ``cls_layout_loss`` = sum of wall focal terms of the samples that have wall positives / #wall positives;
- ``layout_loss``     = mean over wall positives of the summed L1 of the wall parameters.

Divergence from the reference: a batch with no positives divides by 1 instead of 0 (the reference
gives inf/NaN); a term with no positives is an exact zero that stays in the autograd graph.
"""
from __future__ import annotations

import torch
import torch.distributed as dist
import torch.nn.functional as F

from .boxes import box_to_corners

__all__ = ["sigmoid_focal_loss", "diou_loss", "wall_l1_loss", "LossSums", "reduce_losses"]


def sigmoid_focal_loss(logits: torch.Tensor, targets: torch.Tensor, alpha: float = 0.25,
                       gamma: float = 2.0) -> torch.Tensor:
    """Element-wise sigmoid focal loss ``-alpha_t (1 - p_t)^gamma log p_t`` (mmdet ``FocalLoss``).

    Args:
        logits: float [N,C].
        targets: int [N] in ``0..C``; ``C`` means background (all C columns negative).
    Returns:
        float32 [N,C].
    """
    n_cls = logits.shape[1]
    logits = logits.float()
    onehot = (targets.long()[:, None] == torch.arange(n_cls, device=logits.device)).to(logits.dtype)
    p = logits.sigmoid()
    p_t = p * onehot + (1 - p) * (1 - onehot)
    alpha_t = alpha * onehot + (1 - alpha) * (1 - onehot)
    bce = F.binary_cross_entropy_with_logits(logits, onehot, reduction="none")
    return alpha_t * (1 - p_t).pow(gamma) * bce


def _volume(extent: torch.Tensor) -> torch.Tensor:
    """[P,3] box extents -> [P] volumes, as products of the columns (``prod``'s backward looks
    for zeros on the host: a wait for the device)."""
    return extent[:, 0] * extent[:, 1] * extent[:, 2]


def diou_loss(pred: torch.Tensor, target: torch.Tensor, eps: float = 1e-6) -> torch.Tensor:
    """Axis-aligned DIoU loss ``1 - IoU + |c_p - c_t|^2 / diag^2`` of paired boxes.

    Args: pred, target float [P,6] ``(cx,cy,cz,dx,dy,dz)``. ``diag`` is the diagonal of the smallest
    box enclosing both; the union is clamped at ``eps``. Returns float32 [P].
    """
    p, t = box_to_corners(pred.float()), box_to_corners(target.float())
    lo, hi = torch.maximum(p[:, :3], t[:, :3]), torch.minimum(p[:, 3:], t[:, 3:])
    inter = _volume((hi - lo).clamp(min=0))
    vol_p = _volume(p[:, 3:] - p[:, :3])
    vol_t = _volume(t[:, 3:] - t[:, :3])
    iou = inter / (vol_p + vol_t - inter).clamp(min=eps)
    centre2 = ((pred[:, :3].float() - target[:, :3].float()) ** 2).sum(dim=1)
    enclose = torch.maximum(p[:, 3:], t[:, 3:]) - torch.minimum(p[:, :3], t[:, :3])
    diag2 = (enclose ** 2).sum(dim=1).clamp(min=eps)
    return 1 - iou + centre2 / diag2


def wall_l1_loss(pred: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """Summed L1 over wall parameters: [P,n], [P,n] -> float32 [P] (for "bev": |d a|+|d b|+|d h|)."""
    return (pred.float() - target.float()).abs().sum(dim=1)


class LossSums:
    """A batch's dataset-weighted loss sums before normalisation.

    ``det_cls``: focal terms summed over locations, classes and scenes (scalar); ``det_pos``: #box
    positives (int scalar tensor); ``det_reg``: DIoU losses of the positives summed; the same three
    for walls (``layout_cls`` counts only scenes that have wall positives).
    """
    __slots__ = ("det_cls", "det_pos", "det_reg", "layout_cls", "layout_pos", "layout_reg")

    def __init__(self, det_cls, det_pos, det_reg, layout_cls, layout_pos, layout_reg):
        self.det_cls, self.det_pos, self.det_reg = det_cls, det_pos, det_reg
        self.layout_cls, self.layout_pos, self.layout_reg = layout_cls, layout_pos, layout_reg


def _global_counts(counts: torch.Tensor) -> torch.Tensor:
    """Positive counts (float32 [n], on the device) as the batch normalisers: under DDP summed over
    all ranks and divided by the world size, so that DDP's averaging of gradients normalises by
    the global count (the result equals one process with the whole batch); the local counts
    otherwise."""
    if dist.is_available() and dist.is_initialized() and dist.get_world_size() > 1:
        dist.all_reduce(counts)
        counts = counts / dist.get_world_size()
    return counts


def reduce_losses(sums: LossSums, anchor: torch.Tensor) -> dict:
    """Batch normalisation of the loss sums (see the module docstring), on the device: nothing is
    read back.

    ``anchor`` is any scalar of the graph (e.g. the sum of the outputs) used to make zeros that keep
    the graph. Returns ``{"cls_bbox_loss", "bbox_loss", "cls_layout_loss", "layout_loss", "loss"}``,
    float32 scalars; ``"loss"`` is their sum. Under DDP the normalisers are global (see
    ``_global_counts``).
    """
    anchor = anchor.float()
    zero = anchor * 0.0
    counts = _global_counts(torch.stack([torch.as_tensor(c, device=anchor.device).float()
                                         for c in (sums.det_pos, sums.layout_pos)]))
    focal_norm = counts.clamp(min=1.0)                                 # max(#positives, 1)
    reg_norm = torch.where(counts > 0, counts, torch.ones_like(counts))  # a sum of no terms is 0
    out = {
        "cls_bbox_loss": zero + sums.det_cls / focal_norm[0],
        "bbox_loss": zero + sums.det_reg / reg_norm[0],
        "cls_layout_loss": zero + sums.layout_cls / focal_norm[1],
        "layout_loss": zero + sums.layout_reg / reg_norm[1],
    }
    out["loss"] = sum(out.values())
    return out

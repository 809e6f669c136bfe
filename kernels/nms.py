"""Greedy non-maximum suppression for axis-aligned boxes and wall quads, plus box IoU.

Both NMS flavours share one scheme (as mmcv's GPU NMS): a parallel Warp kernel writes, for every
score-sorted candidate ``i``, a bit mask of the later candidates ``j > i`` it suppresses; a serial
walk then goes through the candidates in score order and keeps those no kept candidate suppresses,
touching only the mask rows of kept candidates. Per-label box NMS first groups the
candidates by label (score order inside a group): boxes of different labels never suppress each
other, so each group's greedy walk is independent and both kernels stop at the group's end, which
cuts the work by about the number of labels (18 ScanNet classes: ~10k candidates of an untrained
model took 0.3 s on one CPU core without it); on CUDA the groups' walks run in parallel, one
thread each.
"""
from __future__ import annotations

import torch

from .runtime import check_finite, check_positive, check_same_device, check_tensor, launch, warp

wp = warp()

_MODES = ("bev", "3d")


@wp.func
def _overlap(lo_a: float, hi_a: float, lo_b: float, hi_b: float) -> float:
    return wp.max(wp.min(hi_a, hi_b) - wp.max(lo_a, lo_b), 0.0)


@wp.func
def _box_suppresses(rows: wp.array2d(dtype=wp.float32), i: int, j: int, iou_threshold: float) -> bool:
    """Box IoU of rows i and j (lo (3), hi (3), volume; see :func:`_box_extent`) > threshold."""
    inter = _overlap(rows[i, 0], rows[i, 3], rows[j, 0], rows[j, 3])
    inter *= _overlap(rows[i, 1], rows[i, 4], rows[j, 1], rows[j, 4])
    inter *= _overlap(rows[i, 2], rows[i, 5], rows[j, 2], rows[j, 5])
    union = rows[i, 6] + rows[j, 6] - inter
    iou = float(0.0)
    if union > 0.0:
        iou = inter / union
    return iou > iou_threshold


@wp.func
def _wall_suppresses(rows: wp.array2d(dtype=wp.float32), i: int, j: int, radius2: float) -> bool:
    """All four corners of quads i and j (rows of 4 x (x, y, z)) within sqrt(radius2) of each
    other."""
    for c in range(4):
        dx = rows[i, 3 * c] - rows[j, 3 * c]
        dy = rows[i, 3 * c + 1] - rows[j, 3 * c + 1]
        dz = rows[i, 3 * c + 2] - rows[j, 3 * c + 2]
        if dx * dx + dy * dy + dz * dz > radius2:
            return False
    return True


@wp.kernel
def _suppression_mask(rows: wp.array2d(dtype=wp.float32), walls: int, threshold: float,
                      first_word: wp.array(dtype=wp.int32), group_end: wp.array(dtype=wp.int32),
                      mask: wp.array2d(dtype=wp.int64)):
    """Bit ``j - 64 word`` of ``mask[i, w]`` (word = first_word[i] + w): candidate i suppresses
    candidate j (a later one of its group). rows: box extents [n, 7] with threshold the IoU
    threshold (``walls`` 0), or wall quads [n, 12] with threshold the squared radius (``walls`` 1)."""
    i, w = wp.tid()
    word = first_word[i] + w
    bits = wp.int64(0)
    for j in range(wp.max(word * 64, i + 1), wp.min(word * 64 + 64, group_end[i])):
        hit = bool(False)
        if walls == 1:
            hit = _wall_suppresses(rows, i, j, threshold)
        else:
            hit = _box_suppresses(rows, i, j, threshold)
        if hit:
            bits = bits | (wp.int64(1) << wp.int64(j - word * 64))
    mask[i, w] = bits


def _box_extent(boxes: torch.Tensor, use_z: bool) -> torch.Tensor:
    """[n, 7] float32 lo (3), hi (3), volume of boxes [n, 6]; for BEV (``use_z`` False) z spans
    [0, 1] for every box, so its overlap factor is 1 and the volume is the x-y area."""
    boxes = boxes.float()
    half = 0.5 * boxes[:, 3:]
    lo, hi = boxes[:, :3] - half, boxes[:, :3] + half
    if not use_z:
        lo[:, 2], hi[:, 2] = 0.0, 1.0
    axes = 3 if use_z else 2
    return torch.cat([lo, hi, boxes[:, 3:3 + axes].prod(dim=1, keepdim=True)], 1).contiguous()


@wp.kernel
def _greedy_walk(mask: wp.array2d(dtype=wp.int64), first_word: wp.array(dtype=wp.int32),
                 group_end: wp.array(dtype=wp.int32), removed: wp.array(dtype=wp.int64),
                 kept: wp.array(dtype=wp.int32)):
    """One thread per group (the thread of a group's first candidate; the others return) walks
    its candidates in order: ``kept[i]`` = 1 for those no kept candidate suppressed. Groups may
    share a word of ``removed`` at their boundary, so it is only touched atomically."""
    start = wp.tid()
    if start > 0:
        if group_end[start - 1] != start:
            return
    for i in range(start, group_end[start]):
        word = i // 64
        bits = wp.atomic_or(removed, word, wp.int64(0))  # an atomic read
        if (bits >> wp.int64(i - word * 64)) & wp.int64(1) == wp.int64(0):
            kept[i] = 1
            for w in range(word, (group_end[i] + 63) // 64):
                wp.atomic_or(removed, w, mask[i, w - first_word[i]])


# per device type: whether the suppression mask's rows stop at the widest label group (one host
# read-back; see _greedy)
TRIM_MASK_ROWS = {"cpu": True, "cuda": False}


def _score_order(scores: torch.Tensor, groups: torch.Tensor | None):
    """Candidate order for the greedy walk: by descending score (ties: lower index first), then
    stably by group when ``groups`` (int [n]) is given. Returns (order int64 [n], group_end int32
    [n]: one past the last position of each candidate's group; n everywhere without groups).
    No host sync (searchsorted, not unique)."""
    n = scores.shape[0]
    order = torch.argsort(scores, descending=True, stable=True)
    if groups is None:
        return order, torch.full((n,), n, dtype=torch.int32, device=scores.device)
    order = order.index_select(0, torch.argsort(groups.index_select(0, order), stable=True))
    sorted_groups = groups.index_select(0, order).contiguous()
    return order, torch.searchsorted(sorted_groups, sorted_groups, right=True, out_int32=True)


def _greedy(scores: torch.Tensor, order: torch.Tensor, group_end: torch.Tensor, rows: torch.Tensor,
            walls: bool, threshold: float, device: torch.device) -> torch.Tensor:
    """Run the suppression-mask kernel on the candidates in ``order`` (``rows`` permuted to it,
    see :func:`_score_order` and :func:`_suppression_mask`), then the serial greedy walk. Returns the kept indices by
    descending score (ties: lower index first).

    Mask row i holds the 64-bit words from the one holding candidate i (``first_word``) on. Where
    :data:`TRIM_MASK_ROWS` (CPU) it stops at the widest group's end (the threads past a group's
    end do nothing, but one CPU thread runs them all); else (CUDA) it keeps all n / 64 words,
    which costs no host sync."""
    n = order.shape[0]
    first_word = torch.arange(n, dtype=torch.int32, device=device) // 64
    row_words = (n + 63) // 64
    if TRIM_MASK_ROWS.get(device.type, False):
        row_words = int(((group_end + 63) // 64 - first_word).max())
    mask = torch.empty(n, row_words, dtype=torch.int64, device=device)
    launch(_suppression_mask, (n, row_words), [rows, int(walls), threshold, first_word, group_end, mask],
           device)
    removed = torch.zeros((n + 63) // 64, dtype=torch.int64, device=device)
    flags = torch.zeros(n, dtype=torch.int32, device=device)
    launch(_greedy_walk, n, [mask, first_word, group_end, removed, flags], device)
    kept = torch.sort(order.index_select(0, flags.nonzero().squeeze(1))).values
    return kept.index_select(0, torch.argsort(scores.index_select(0, kept), descending=True,
                                              stable=True))


def _check_scores(scores, n: int) -> None:
    check_tensor("scores", scores, ndim=1, floating=True)
    if scores.shape[0] != n:
        raise ValueError(f"scores has {scores.shape[0]} entries but there are {n} candidates")


def nms_boxes(boxes: torch.Tensor, scores: torch.Tensor, labels: torch.Tensor | None,
              iou_threshold: float, mode: str = "bev") -> torch.Tensor:
    """Greedy NMS of axis-aligned boxes.

    Args:
        boxes: float [K,6] ``(cx, cy, cz, dx, dy, dz)``, metres.
        scores: float [K]; ties keep the lower index first.
        labels: int [K] or None; with labels, only boxes of one label suppress each other.
        iou_threshold: a box is dropped when its IoU with a kept box is ``> iou_threshold``.
        mode: ``"bev"`` (x-y IoU, TUN3D's and mmcv's ``nms3d_normal``) or ``"3d"``.

    Returns:
        int64 [k] indices of kept boxes, by descending score.
    """
    check_tensor("boxes", boxes, ndim=2, last_dim=6, floating=True)
    _check_scores(scores, boxes.shape[0])
    if labels is not None:
        check_tensor("labels", labels, ndim=1, dtypes=(torch.int32, torch.int64))
        if labels.shape[0] != boxes.shape[0]:
            raise ValueError(f"labels has {labels.shape[0]} entries but boxes has {boxes.shape[0]}")
    if mode not in _MODES:
        raise ValueError(f"mode must be 'bev' or '3d', got {mode!r}")
    iou_threshold = float(iou_threshold)
    device = check_same_device(boxes=boxes, scores=scores, labels=labels)
    check_finite(boxes=boxes, scores=scores)
    if boxes.shape[0] == 0:
        return torch.empty(0, dtype=torch.int64, device=device)
    order, group_end = _score_order(scores, labels)
    extent = _box_extent(boxes.index_select(0, order), mode == "3d")
    return _greedy(scores, order, group_end, extent, False, iou_threshold, device)


def nms_walls(quads: torch.Tensor, scores: torch.Tensor, radius: float) -> torch.Tensor:
    """TUN3D's wall NMS: drop a quad whose four corners are all within ``radius`` (metres) of the
    index-aligned corners of a kept, higher-scoring quad.

    Args:
        quads: float [K,4,3] wall corners ``[a_bottom, b_bottom, a_top, b_top]``.
        scores: float [K].
        radius: metres (> 0).

    Returns:
        int64 [k] indices of kept quads, by descending score.
    """
    check_tensor("quads", quads, ndim=3, shape_tail=(4, 3), floating=True)
    _check_scores(scores, quads.shape[0])
    radius = check_positive("radius", radius)
    device = check_same_device(quads=quads, scores=scores)
    check_finite(quads=quads, scores=scores)
    if quads.shape[0] == 0:
        return torch.empty(0, dtype=torch.int64, device=device)
    order, group_end = _score_order(scores, None)
    rows = quads.index_select(0, order).reshape(-1, 12).float().contiguous()
    return _greedy(scores, order, group_end, rows, True, radius * radius, device)


def box_iou(a: torch.Tensor, b: torch.Tensor, mode: str = "3d") -> torch.Tensor:
    """Pairwise IoU of axis-aligned boxes, differentiable.

    Args:
        a: float [A,6], b: float [B,6] ``(cx, cy, cz, dx, dy, dz)``.
        mode: ``"3d"`` (volume IoU) or ``"bev"`` (x-y area IoU).

    Returns:
        float [A,B].
    """
    check_tensor("a", a, ndim=2, last_dim=6, floating=True)
    check_tensor("b", b, ndim=2, last_dim=6, floating=True)
    check_same_device(a=a, b=b)
    if mode not in _MODES:
        raise ValueError(f"mode must be 'bev' or '3d', got {mode!r}")
    axes = 3 if mode == "3d" else 2
    ca, sa = a[:, None, :axes], a[:, None, 3:3 + axes]
    cb, sb = b[None, :, :axes], b[None, :, 3:3 + axes]
    lo = torch.maximum(ca - sa / 2, cb - sb / 2)
    hi = torch.minimum(ca + sa / 2, cb + sb / 2)
    inter = (hi - lo).clamp(min=0).prod(-1)
    union = sa.prod(-1) + sb.prod(-1) - inter
    return torch.where(union > 0, inter / union.clamp(min=torch.finfo(union.dtype).tiny),
                       torch.zeros_like(inter))

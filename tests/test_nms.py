"""kernels.nms_boxes / nms_walls / box_iou against slow numpy references."""
import numpy as np
import pytest
import torch

import kernels


def reference_iou(a, b, axes):
    lo = np.maximum(a[:axes] - a[3:3 + axes] / 2, b[:axes] - b[3:3 + axes] / 2)
    hi = np.minimum(a[:axes] + a[3:3 + axes] / 2, b[:axes] + b[3:3 + axes] / 2)
    inter = np.prod(np.clip(hi - lo, 0, None))
    union = np.prod(a[3:3 + axes]) + np.prod(b[3:3 + axes]) - inter
    return inter / union if union > 0 else 0.0


def reference_nms(boxes, scores, labels, thr, axes):
    order = sorted(range(len(scores)), key=lambda i: (-scores[i], i))
    kept = []
    for i in order:
        if all(labels[i] != labels[k] or reference_iou(boxes[i], boxes[k], axes) <= thr for k in kept):
            kept.append(i)
    return kept


def reference_wall_nms(quads, scores, radius):
    order = sorted(range(len(scores)), key=lambda i: (-scores[i], i))
    kept = []
    for i in order:
        if not any(np.all(np.linalg.norm(quads[i] - quads[k], axis=1) <= radius) for k in kept):
            kept.append(i)
    return kept


def _boxes(n, rng, spread=4.0):
    centres = rng.uniform(-spread, spread, (n, 3))
    sizes = rng.uniform(0.3, 2.0, (n, 3))
    return np.concatenate([centres, sizes], 1).astype(np.float32)


@pytest.mark.parametrize("mode, axes", [("bev", 2), ("3d", 3)])
@pytest.mark.parametrize("n", [0, 1, 2, 63, 64, 65, 300])
@pytest.mark.parametrize("per_class", [False, True])
def test_nms_boxes_matches_reference(device, mode, axes, n, per_class):
    rng = np.random.default_rng(n + 10 * axes)
    boxes = _boxes(n, rng)
    scores = rng.uniform(size=n).astype(np.float32)
    labels = rng.integers(0, 3, n)
    expected = reference_nms(boxes, scores, labels if per_class else np.zeros(n), 0.25, axes)
    kept = kernels.nms_boxes(torch.from_numpy(boxes).to(device), torch.from_numpy(scores).to(device),
                             torch.from_numpy(labels).to(device) if per_class else None, 0.25, mode=mode)
    assert kept.dtype == torch.int64
    assert kept.cpu().tolist() == expected


def test_nms_score_ties_and_duplicates(device):
    box = [0.0, 0.0, 0.0, 1.0, 1.0, 1.0]
    boxes = torch.tensor([box, box, box, [5, 5, 5, 1, 1, 1]], device=device)
    scores = torch.tensor([0.5, 0.9, 0.9, 0.1], device=device)
    # equal scores: the lower index wins; exact duplicates (IoU 1) are suppressed
    assert kernels.nms_boxes(boxes, scores, None, 0.5).tolist() == [1, 3]
    # IoU exactly at the threshold is kept (strict >)
    half = torch.tensor([[0, 0, 0, 2, 1, 1], [0.5, 0, 0, 1, 1, 1]], device=device, dtype=torch.float32)
    assert kernels.nms_boxes(half, torch.tensor([1.0, 0.5], device=device), None, 0.5).tolist() == [0, 1]
    assert kernels.nms_boxes(half, torch.tensor([1.0, 0.5], device=device), None, 0.49).tolist() == [0]


def test_nms_bev_ignores_z(device):
    boxes = torch.tensor([[0, 0, 0, 1, 1, 1], [0, 0, 5, 1, 1, 1]], device=device, dtype=torch.float32)
    scores = torch.tensor([1.0, 0.5], device=device)
    assert kernels.nms_boxes(boxes, scores, None, 0.5, mode="bev").tolist() == [0]
    assert kernels.nms_boxes(boxes, scores, None, 0.5, mode="3d").tolist() == [0, 1]


def test_nms_many_boxes(device):
    rng = np.random.default_rng(5)
    boxes = _boxes(2000, rng, spread=6.0)
    scores = rng.uniform(size=2000).astype(np.float32)
    labels = rng.integers(0, 18, 2000)
    expected = reference_nms(boxes, scores, labels, 0.5, 2)
    kept = kernels.nms_boxes(torch.from_numpy(boxes).to(device), torch.from_numpy(scores).to(device),
                             torch.from_numpy(labels).to(device), 0.5)
    assert kept.cpu().tolist() == expected


@pytest.mark.parametrize("n", [0, 1, 70, 200])
def test_nms_walls_matches_reference(device, n):
    rng = np.random.default_rng(n)
    base = rng.uniform(-3, 3, (max(n // 4, 1), 4, 3))
    quads = (base[rng.integers(0, len(base), n)] + rng.normal(0, 0.4, (n, 4, 3))).astype(np.float32)
    scores = rng.uniform(size=n).astype(np.float32)
    expected = reference_wall_nms(quads, scores, 0.75)
    kept = kernels.nms_walls(torch.from_numpy(quads).to(device), torch.from_numpy(scores).to(device), 0.75)
    assert kept.cpu().tolist() == expected
    if n > 1:
        assert len(expected) < n  # the case actually exercises suppression


def test_nms_walls_is_index_aligned(device):
    quad = torch.tensor([[0, 0, 0], [2, 0, 0], [0, 0, 3], [2, 0, 3]], dtype=torch.float32, device=device)
    swapped = quad[[1, 0, 3, 2]]  # same wall walked the other way: corners not index-aligned
    quads = torch.stack([quad, swapped, quad + 0.1])
    kept = kernels.nms_walls(quads, torch.tensor([0.9, 0.8, 0.7], device=device), 0.75)
    assert kept.tolist() == [0, 1]


@pytest.mark.parametrize("mode, axes", [("bev", 2), ("3d", 3)])
def test_box_iou(device, mode, axes):
    rng = np.random.default_rng(1)
    a, b = _boxes(7, rng, 1.0), _boxes(5, rng, 1.0)
    iou = kernels.box_iou(torch.from_numpy(a).to(device), torch.from_numpy(b).to(device), mode)
    expected = np.array([[reference_iou(x, y, axes) for y in b] for x in a])
    np.testing.assert_allclose(iou.cpu().numpy(), expected, rtol=1e-5, atol=1e-6)
    assert (expected > 0).any() and (expected == 0).any()


def test_box_iou_gradcheck():
    a = torch.tensor([[0.0, 0.0, 0.0, 1.0, 1.2, 0.8]], dtype=torch.float64, requires_grad=True)
    b = torch.tensor([[0.3, 0.2, 0.1, 1.1, 0.9, 1.0]], dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda x, y: kernels.box_iou(x, y, "3d"), (a, b))


@pytest.mark.parametrize("call, error, match", [
    (lambda: kernels.nms_boxes(torch.zeros(3, 7), torch.zeros(3), None, 0.5), ValueError, "boxes"),
    (lambda: kernels.nms_boxes(torch.zeros(3, 6), torch.zeros(2), None, 0.5), ValueError, "scores"),
    (lambda: kernels.nms_boxes(torch.zeros(3, 6), torch.zeros(3), torch.zeros(3), 0.5), TypeError, "labels"),
    (lambda: kernels.nms_boxes(torch.zeros(3, 6), torch.zeros(3), None, 0.5, mode="2d"), ValueError, "mode"),
    (lambda: kernels.nms_boxes(torch.full((1, 6), float("nan")), torch.zeros(1), None, 0.5), ValueError, "boxes"),
    (lambda: kernels.nms_boxes(torch.zeros(2, 6), torch.tensor([0.5, float("inf")]), None, 0.5),
     ValueError, "scores contains NaN"),
    (lambda: kernels.nms_walls(torch.zeros(2, 4, 3), torch.tensor([float("nan"), 0.5]), 0.5),
     ValueError, "scores contains NaN"),
    (lambda: kernels.nms_walls(torch.full((1, 4, 3), float("inf")), torch.zeros(1), 0.5),
     ValueError, "quads contains NaN"),
    (lambda: kernels.nms_walls(torch.zeros(3, 4, 2), torch.zeros(3), 0.5), ValueError, "quads"),
    (lambda: kernels.nms_walls(torch.zeros(3, 4, 3), torch.zeros(3), -1.0), ValueError, "radius"),
])
def test_bad_input(call, error, match):
    with pytest.raises(error, match=match):
        call()


def test_nms_per_label_score_ties_keep_index_order(device):
    # equal scores across and within labels: the output is by descending score, lower index first,
    # exactly as one greedy walk over all candidates (the per-label grouping must not reorder)
    rng = np.random.default_rng(11)
    boxes = _boxes(200, rng, spread=2.0)
    scores = rng.choice(np.array([0.2, 0.5, 0.9], dtype=np.float32), 200)
    labels = rng.integers(0, 4, 200)
    expected = reference_nms(boxes, scores, labels, 0.3, 2)
    kept = kernels.nms_boxes(torch.from_numpy(boxes).to(device), torch.from_numpy(scores).to(device),
                             torch.from_numpy(labels).to(device), 0.3)
    assert kept.cpu().tolist() == expected

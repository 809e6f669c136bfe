import math

import numpy as np
import torch

from tun3d.model.losses import LossSums, diou_loss, reduce_losses, sigmoid_focal_loss, wall_l1_loss


def test_focal_against_direct_formula(device):
    g = torch.Generator().manual_seed(0)
    logits = (torch.randn(50, 4, generator=g, dtype=torch.float64) * 3)
    targets = torch.randint(0, 5, (50,), generator=g)  # 4 = background
    out = sigmoid_focal_loss(logits.to(device), targets.to(device)).cpu().double().numpy()
    x, t = logits.numpy(), targets.numpy()
    ref = np.zeros_like(x)
    for i in range(50):
        for c in range(4):
            p = 1 / (1 + math.exp(-x[i, c]))
            if t[i] == c:
                ref[i, c] = -0.25 * (1 - p) ** 2 * math.log(p)
            else:
                ref[i, c] = -0.75 * p ** 2 * math.log(1 - p)
    np.testing.assert_allclose(out, ref, rtol=1e-5, atol=1e-7)


def test_focal_is_stable_for_large_logits():
    out = sigmoid_focal_loss(torch.tensor([[80.0, -80.0]]), torch.tensor([1]))
    assert torch.isfinite(out).all()
    # column 0: negative with p ~ 1 -> loss ~ 0.75 * 80; column 1: positive with p ~ 0 -> 0.25 * 80
    torch.testing.assert_close(out, torch.tensor([[60.0, 20.0]]))


def test_diou_hand_values(device):
    unit = torch.tensor([[0.0, 0, 0, 1, 1, 1]], device=device)
    shifted = torch.tensor([[0.5, 0, 0, 1, 1, 1]], device=device)
    # IoU = 0.5 / 1.5; centre distance^2 = 0.25; enclosing box 1.5 x 1 x 1 -> diag^2 = 4.25
    expected = 1 - 1 / 3 + 0.25 / 4.25
    torch.testing.assert_close(diou_loss(shifted, unit).cpu(), torch.tensor([expected]))
    torch.testing.assert_close(diou_loss(unit, unit).cpu(), torch.tensor([0.0]))
    # disjoint: IoU 0; centres 3 apart in x; enclosing 4 x 1 x 1
    far = torch.tensor([[3.0, 0, 0, 1, 1, 1]], device=device)
    torch.testing.assert_close(diou_loss(far, unit).cpu(), torch.tensor([1 + 9 / 18]))
    # nested: a 2x2x2 box around the unit cube, same centre: 1 - 1/8
    big = torch.tensor([[0.0, 0, 0, 2, 2, 2]], device=device)
    torch.testing.assert_close(diou_loss(big, unit).cpu(), torch.tensor([1 - 1 / 8]))


def test_diou_gradient_flows_to_sizes():
    pred = torch.tensor([[0.2, 0.1, 0.0, 1.5, 0.8, 1.0]], requires_grad=True)
    diou_loss(pred, torch.tensor([[0.0, 0, 0, 1, 1, 1]])).sum().backward()
    assert torch.isfinite(pred.grad).all() and pred.grad.abs().sum() > 0


def test_wall_l1():
    pred = torch.tensor([[1.0, 2, 3, 4, 2.5], [0, 0, 0, 0, 1]])
    target = torch.tensor([[1.5, 2, 2, 4, 3.0], [0, 0, 0, 0, 1]])
    torch.testing.assert_close(wall_l1_loss(pred, target), torch.tensor([2.0, 0.0]))


def test_reduce_losses_hand_values():
    sums = LossSums(torch.tensor(8.0), torch.tensor(4), torch.tensor(1.6),
                    torch.tensor(1.0), torch.tensor(1), torch.tensor(2.0))
    out = reduce_losses(sums, torch.tensor(0.0))
    torch.testing.assert_close(out["cls_bbox_loss"], torch.tensor(8.0 / 4))
    torch.testing.assert_close(out["bbox_loss"], torch.tensor(0.4))
    torch.testing.assert_close(out["cls_layout_loss"], torch.tensor(1.0))
    torch.testing.assert_close(out["layout_loss"], torch.tensor(2.0))
    torch.testing.assert_close(out["loss"], torch.tensor(2.0 + 0.4 + 1.0 + 2.0))


def test_reduce_losses_without_positives_keeps_graph():
    w = torch.tensor(2.0, requires_grad=True)
    sums = LossSums(w * 3, torch.tensor(0), torch.zeros(0).sum(), w * 0, torch.tensor(0), torch.zeros(0).sum())
    out = reduce_losses(sums, w)
    torch.testing.assert_close(out["cls_bbox_loss"], torch.tensor(6.0))  # divided by max(0, 1)
    assert out["bbox_loss"].item() == 0 and out["layout_loss"].item() == 0
    out["loss"].backward()
    torch.testing.assert_close(w.grad, torch.tensor(3.0))

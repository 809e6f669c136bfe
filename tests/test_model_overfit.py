"""Overfit one small hand-built room from scratch on CPU: the losses fall and ``predict`` recovers
every box (same label, 3D IoU > 0.5, score > 0.5) and every wall (all four corners within 0.2 m).

Smaller than the reference to fit the time: the ``synthetic_small`` config (2 cm voxels, so the
head levels are 0.32 / 0.64 m) with 16/32/32/32 planes, one block per stage and a 32-channel neck;
~3.5k points. One scene per batch: BatchNorm of the layout head's per-scene z code then sees a
single distinct row while training, and a fast schedule leaves BN's running averages behind, so the
statistics are re-estimated on the training scene before evaluating (standard "precise BN").
"""
import numpy as np
import pytest
import torch

import kernels
import tun3d
from tun3d.model.configs import SCANNET_CLASSES

TINY = dict(backbone_planes=(16, 32, 32, 32), backbone_blocks=(1, 1, 1, 1), neck_channels=32)


def _box_surface(rng, box, n):
    """n points on the 5 visible faces (not the bottom) of an axis-aligned box."""
    c, d = box[:3], box[3:]
    areas = np.array([d[0] * d[1], d[1] * d[2], d[1] * d[2], d[0] * d[2], d[0] * d[2]])
    face = rng.choice(5, n, p=areas / areas.sum())
    u = rng.uniform(-0.5, 0.5, (n, 3))
    axis_sign = [(2, 1), (0, -1), (0, 1), (1, -1), (1, 1)]
    for f, (axis, sign) in enumerate(axis_sign):
        u[face == f, axis] = 0.5 * sign
    return c + u * d


def hand_built_room(seed=0):
    """A 3.2 x 2.6 x 2.6 m room: floor and 4 walls, a bed, a table, a chair and a cabinet."""
    rng = np.random.default_rng(seed)
    sx, sy, h = 3.2, 2.6, 2.6
    corners = [(0, 0), (0, sy), (sx, sy), (sx, 0)]  # clockwise: the room is right of a -> b
    walls = np.array([[[*a, 0], [*b, 0], [*a, h], [*b, h]]
                      for a, b in zip(corners, corners[1:] + corners[:1])], np.float32)
    parts = [np.c_[rng.uniform(0, sx, 1200), rng.uniform(0, sy, 1200), np.zeros(1200)]]
    colours = [np.full((1200, 3), 170.0)]
    for a, b, _, _ in walls:
        t, z = rng.uniform(0, 1, (400, 1)), rng.uniform(0, h, (400, 1))
        parts.append(np.c_[a[:2] + t * (b[:2] - a[:2]), z])
        colours.append(np.full((400, 3), 215.0))
    boxes = np.array([[1.1, 0.8, 0.25, 2.0, 1.4, 0.5],     # bed
                      [2.6, 1.9, 0.375, 1.0, 0.7, 0.75],   # table
                      [2.6, 1.1, 0.45, 0.45, 0.45, 0.9],   # chair
                      [0.3, 2.1, 0.5, 0.5, 0.9, 1.0]], np.float32)  # cabinet
    labels = np.array([SCANNET_CLASSES.index(c) for c in ("bed", "table", "chair", "cabinet")])
    for box, colour in zip(boxes, ((60, 80, 130), (150, 105, 60), (140, 50, 50), (90, 110, 80))):
        parts.append(_box_surface(rng, box, 250))
        colours.append(np.tile(colour, (250, 1)).astype(np.float64))
    xyz = np.concatenate(parts) + rng.normal(0, 0.003, (sum(len(p) for p in parts), 3))
    rgb = np.clip(np.concatenate(colours) + rng.normal(0, 8, (len(xyz), 3)), 0, 255)
    return {"name": "hand_built_room", "points": np.c_[xyz, rgb].astype(np.float32),
            "boxes": boxes, "labels": labels, "walls": walls, "classes": SCANNET_CLASSES}


def _recalibrate_batchnorm(model, scenes, passes=3):
    with torch.no_grad():
        for m in model.modules():
            if isinstance(m, torch.nn.modules.batchnorm._BatchNorm):
                m.reset_running_stats()
                m.momentum = None  # cumulative average over the passes
        model.train()
        for _ in range(passes):
            model(scenes)


def test_overfit_one_room(one_thread):
    torch.manual_seed(0)
    scene = hand_built_room()
    model = tun3d.TUN3D.from_config("synthetic_small", **TINY)
    iters = 200
    opt = torch.optim.AdamW(model.parameters(), lr=1e-2, weight_decay=1e-4)
    sched = torch.optim.lr_scheduler.MultiStepLR(opt, [int(0.8 * iters)], 0.1)
    history = []
    for _ in range(iters):
        out = model([scene])
        opt.zero_grad()
        out["loss"].backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), 10.0)
        opt.step()
        sched.step()
        history.append({k: float(v.detach()) for k, v in out.items()})
    first, last = history[0], np.mean([h["loss"] for h in history[-10:]])
    assert last < 0.2 * first["loss"], (first, history[-1])
    for key in ("cls_bbox_loss", "bbox_loss", "cls_layout_loss", "layout_loss"):
        assert history[-1][key] < 0.5 * first[key], (key, first, history[-1])

    _recalibrate_batchnorm(model, [scene])
    pred = model.predict(scene["points"])
    gt_boxes, gt_labels = torch.from_numpy(scene["boxes"]), torch.from_numpy(scene["labels"])
    confident = pred["scores"] > 0.5
    iou = kernels.box_iou(gt_boxes, pred["boxes"][confident], mode="3d")
    same = gt_labels[:, None] == pred["labels"][confident][None, :]
    best_iou = (iou * same).max(dim=1).values
    print("best IoU per box", best_iou.tolist())
    assert bool((best_iou > 0.5).all()), best_iou

    gt_walls = torch.from_numpy(scene["walls"])
    assert len(pred["walls"]) >= len(gt_walls)
    corner_err = (gt_walls[:, None] - pred["walls"][None]).norm(dim=-1).max(dim=-1).values
    best_err = corner_err.min(dim=1).values
    print("best corner error per wall (m)", best_err.tolist())
    assert bool((best_err < 0.2).all()), best_err

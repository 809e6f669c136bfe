import math

import numpy as np
import torch

import kernels
from tun3d.model.batch import collate
from tun3d.model.configs import InferenceConfig
from tun3d.model.postprocess import (contained_walls, merge_suppressed, postprocess_detections,
                                     postprocess_walls, walls_to_boxes)
from tun3d.model.walls import get_wall_param


def _logit(p):
    return math.log(p / (1 - p))


def test_detections_nms_threshold_and_classes(device):
    loc = torch.zeros(5, 3, device=device)
    reg = torch.zeros(5, 6, device=device)  # unit boxes at the locations
    reg[1, 0] = 0.1   # overlaps box 0 (BEV IoU 0.9/1.1 > 0.5)
    reg[2, 0] = 3.0   # far away
    reg[4, 0] = 0.2   # overlaps box 0, another class
    logits = torch.full((5, 3), -20.0, device=device)
    logits[0, 0], logits[1, 0], logits[2, 0] = _logit(0.9), _logit(0.8), _logit(0.3)
    logits[3, 1] = _logit(0.005)  # below score_thr
    logits[4, 2] = _logit(0.6)
    boxes, scores, labels = postprocess_detections(loc, reg, logits, InferenceConfig())
    assert labels.cpu().tolist() == [0, 2, 0]
    np.testing.assert_allclose(scores.cpu().numpy(), [0.9, 0.6, 0.3], rtol=1e-5)
    np.testing.assert_allclose(boxes.cpu().numpy()[:, 0], [0.0, 0.2, 3.0], atol=1e-6)
    np.testing.assert_allclose(boxes.cpu().numpy()[:, 3:], 1.0, atol=1e-6)


def test_detections_nms_pre_keeps_top_locations():
    loc = torch.arange(6, dtype=torch.float32)[:, None].repeat(1, 3) * 5  # far apart: no NMS
    reg = torch.zeros(6, 6)
    logits = torch.tensor([[_logit(p)] for p in (0.2, 0.9, 0.5, 0.7, 0.1, 0.3)])
    _, scores, _ = postprocess_detections(loc, reg, logits, InferenceConfig(nms_pre=3))
    np.testing.assert_allclose(scores.numpy(), [0.9, 0.7, 0.5], rtol=1e-5)


def test_walls_threshold_and_radius_nms(device):
    param = get_wall_param("bev")
    loc = torch.zeros(4, 2, device=device)
    raw = torch.zeros(4, 5, device=device)
    raw[:, 2] = 3.0                   # a=(0,0), b=(3,0)
    raw[:, 4] = math.log(2.5)
    raw[1, 0] = 0.3                   # a moved 0.3 m: suppressed at radius 0.75
    raw[2, 1] = 1.0                   # moved 1 m: kept
    logits = torch.tensor([_logit(0.9), _logit(0.8), _logit(0.7), _logit(0.4)], device=device)
    quads, scores = postprocess_walls(loc, raw, logits, param, InferenceConfig())
    np.testing.assert_allclose(scores.cpu().numpy(), [0.9, 0.7], rtol=1e-5)
    expected0 = np.array([[0, 0, 0], [3, 0, 0], [0, 0, 2.5], [3, 0, 2.5]])
    np.testing.assert_allclose(quads[0].cpu().numpy(), expected0, atol=1e-5)
    np.testing.assert_allclose(quads[1].cpu().numpy()[0], [0, 1, 0], atol=1e-5)


def test_wall_merge_takes_the_score_weighted_cluster_mean(device):
    """A (0.9, x=0), B (0.8, x=0.5), C (0.7, x=1): NMS at 0.75 keeps A and C; B is within 0.75 of
    both but was suppressed by A, so it joins A's mean only."""
    base = torch.tensor([[0.0, 0, 0], [3, 0, 0], [0, 0, 2.5], [3, 0, 2.5]], device=device)
    quads = torch.stack([base + torch.tensor([dx, 0.0, 0.0], device=device) for dx in (0.0, 0.5, 1.0)])
    scores = torch.tensor([0.9, 0.8, 0.7], device=device)
    kept = kernels.nms_walls(quads, scores, 0.75)
    assert kept.tolist() == [0, 2]
    merged = merge_suppressed(quads, scores, kept, 0.75)
    np.testing.assert_allclose(merged[0].cpu().numpy(), (base + torch.tensor([0.8 * 0.5 / 1.7, 0, 0],
                               device=device)).cpu().numpy(), atol=1e-6)
    np.testing.assert_allclose(merged[1].cpu().numpy(), quads[2].cpu().numpy(), atol=1e-6)


def test_postprocess_walls_with_merge(device):
    param = get_wall_param("bev")
    loc = torch.zeros(3, 2, device=device)
    raw = torch.zeros(3, 5, device=device)
    raw[:, 2], raw[:, 4] = 3.0, math.log(2.5)
    raw[1, 0] = 0.3                   # suppressed by the first at radius 0.75
    raw[2, 1] = 1.0                   # kept
    logits = torch.tensor([_logit(0.9), _logit(0.8), _logit(0.7)], device=device)
    quads, scores = postprocess_walls(loc, raw, logits, param, InferenceConfig(wall_merge=True))
    candidates = param.decode_raw(raw, loc)
    np.testing.assert_allclose(scores.cpu().numpy(), [0.9, 0.7], rtol=1e-5)
    want = (0.9 * candidates[0] + 0.8 * candidates[1]) / 1.7
    np.testing.assert_allclose(quads[0].cpu().numpy(), want.cpu().numpy(), atol=1e-5)
    np.testing.assert_allclose(quads[1].cpu().numpy(), candidates[2].cpu().numpy(), atol=1e-5)


def _bev_quads(segments, device, height=2.5):
    """[W,4,3] vertical quads from BEV segments (ax, ay, bx, by)."""
    seg = torch.tensor(segments, dtype=torch.float32, device=device)
    a, b = seg[:, :2], seg[:, 2:]
    z = torch.zeros(len(seg), 1, device=device)
    return torch.stack([torch.cat([a, z], 1), torch.cat([b, z], 1),
                        torch.cat([a, z + height], 1), torch.cat([b, z + height], 1)], dim=1)


def test_contained_walls(device):
    quads = _bev_quads([
        (0, 0, 6, 0),          # 0 a long wall
        (1, 0.1, 3, 0.1),      # 1 a piece of it, 0.1 m off its line: contained
        (6, 0, 6, 4),          # 2 perpendicular, meeting it at the corner
        (1, 1, 3, 1),          # 3 parallel but 1 m away
        (5, 0, 8, 0),          # 4 overhangs: a third of it lies along wall 0
        (4.5, -0.05, 2.5, 0.05),  # 5 a reversed piece, 2.9 degrees off: contained
        (2, 0, 2.5, 0.29),     # 6 ends within 0.3 m but 30 degrees off
        (0, -3, 1, -3),        # 7 a piece of the longer wall 8, which scores lower
        (-1, -3, 3, -3),       # 8 only a quarter of it lies along wall 7
    ], device)
    assert contained_walls(quads).cpu().tolist() == [False, True, False, False, False, True, False,
                                                     False, False]


def test_postprocess_walls_drops_contained_pieces(device):
    param = get_wall_param("bev")
    loc = torch.zeros(2, 2, device=device)
    raw = torch.zeros(2, 5, device=device)
    raw[:, 4] = math.log(2.5)
    raw[0, 2] = 6.0                   # (0,0) -> (6,0)
    raw[1, 0], raw[1, 2] = 1.0, 3.0   # (1,0) -> (3,0): far from wall 0's corners, inside its extent
    logits = torch.tensor([_logit(0.9), _logit(0.8)], device=device)
    assert postprocess_walls(loc, raw, logits, param, InferenceConfig())[0].shape[0] == 2
    quads, scores = postprocess_walls(loc, raw, logits, param, InferenceConfig(drop_contained=True))
    np.testing.assert_allclose(scores.cpu().numpy(), [0.9], rtol=1e-5)
    np.testing.assert_allclose(quads[0, :2, :2].cpu().numpy(), [[0, 0], [6, 0]], atol=1e-5)


def test_long_walls_have_their_own_threshold(device):
    param = get_wall_param("bev")
    loc = torch.zeros(2, 2, device=device)
    raw = torch.zeros(2, 5, device=device)
    raw[:, 4] = math.log(2.5)
    raw[0, 2] = 6.0                          # 6 m
    raw[1, 1], raw[1, 3] = 2.0, 3.0          # (0,2) -> (1,2): 1 m
    logits = torch.full((2,), _logit(0.6), device=device)
    assert postprocess_walls(loc, raw, logits, param, InferenceConfig(score_thr_layout=0.7))[0].shape[0] == 0
    cfg = InferenceConfig(score_thr_layout=0.7, long_wall=4.0, score_thr_long_wall=0.5)
    quads, _ = postprocess_walls(loc, raw, logits, param, cfg)
    np.testing.assert_allclose(quads[:, :2, :2].cpu().numpy(), [[[0, 0], [6, 0]]], atol=1e-5)


def test_walls_second_box_nms():
    param = get_wall_param("bev")
    loc = torch.zeros(2, 2)
    raw = torch.tensor([[0.0, 0, 3, 0, math.log(2.5)], [0.0, 0.02, 3, 0.02, math.log(2.5)]])
    logits = torch.tensor([_logit(0.9), _logit(0.8)])
    cfg = InferenceConfig(nms_radius=0.01)
    assert postprocess_walls(loc, raw, logits, param, cfg)[0].shape[0] == 2
    cfg = InferenceConfig(nms_radius=0.01, iou_thr_layout=0.1)
    assert postprocess_walls(loc, raw, logits, param, cfg)[0].shape[0] == 1


def test_walls_to_boxes_thickens():
    q = torch.tensor([[[0.0, 1, 0], [3, 1, 0], [0, 1, 2], [3, 1, 2]]])
    torch.testing.assert_close(walls_to_boxes(q, 0.1), torch.tensor([[1.5, 1, 1, 3, 0.1, 2]]))


def test_collate_voxels_and_targets():
    rng = np.random.default_rng(0)
    scenes = []
    for b in range(2):
        pts = np.concatenate([rng.uniform(0, 1, (200, 3)), rng.integers(0, 256, (200, 3))], 1)
        scenes.append({"name": f"s{b}", "points": pts.astype(np.float32),
                       "boxes": np.ones((b + 1, 6), np.float32), "labels": np.arange(b + 1),
                       "walls": np.zeros((2, 4, 3), np.float32)})
    batch = collate(scenes, 0.25, color_mean=127.5)
    assert len(batch) == 2 and batch.coords.dtype == torch.int32
    for b, s in enumerate(scenes):
        cells = np.floor(s["points"][:, :3] / 0.25).astype(np.int64)
        uniq = {tuple(c) for c in cells}
        mine = batch.coords[batch.coords[:, 0] == b][:, 1:].numpy()
        assert {tuple(c) for c in mine} == uniq and len(mine) == len(uniq)
        # "first" reduction: the colour of the first point of every voxel
        feats = batch.feats[batch.coords[:, 0] == b].numpy()
        for c, f in zip(mine, feats):
            first = np.nonzero((cells == c).all(1))[0][0]
            np.testing.assert_allclose(f, (s["points"][first, 3:] - 127.5) / 255, rtol=1e-6)
        assert batch.boxes[b].shape == (b + 1, 6) and batch.labels[b].dtype == torch.int64
        assert batch.walls[b].shape == (2, 4, 3)
    empty = collate([{"points": scenes[0]["points"]}], 0.25)
    assert empty.boxes[0].shape == (0, 6) and empty.walls[0].shape == (0, 4, 3)

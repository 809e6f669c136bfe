"""eval.metrics on hand-computed cases (expected values are derived in the comments)."""
import math

import numpy as np
import pytest
import torch

from eval.metrics import (detection_map, layout_f1, structured3d_f1, thin_boxes_to_quads,
                          thin_quad_ious, voc_ap)


def box(x, y=0.0, z=0.0, dx=1.0, dy=1.0, dz=1.0):
    return [x, y, z, dx, dy, dz]


def scene_pred(boxes, scores, labels):
    return {"boxes": np.array(boxes, dtype=np.float32).reshape(-1, 6),
            "scores": np.array(scores, dtype=np.float32), "labels": np.array(labels, dtype=np.int64)}


def scene_gt(boxes, labels):
    return {"boxes": np.array(boxes, dtype=np.float32).reshape(-1, 6), "labels": np.array(labels, dtype=np.int64)}


# ----------------------------------------------------------------------------- detection mAP

def test_voc_ap_hand():
    # rec [.5,.5,1], prec [1,.5,2/3]: envelope 1 on (0,.5], 2/3 on (.5,1] -> .5 + .5*2/3
    assert voc_ap(np.array([0.5, 0.5, 1.0]), np.array([1.0, 0.5, 2 / 3])) == pytest.approx(5 / 6)
    assert voc_ap(np.array([0.0, 0.0]), np.array([0.0, 0.0])) == 0.0


def test_detection_perfect():
    gts = [scene_gt([box(0), box(3, dx=2)], [0, 1]), scene_gt([box(1, 1, 1)], [0])]
    preds = [scene_pred(g["boxes"], np.linspace(0.9, 0.5, len(g["boxes"])), g["labels"]) for g in gts]
    out = detection_map(preds, gts)
    for k in ("mAP@0.25", "mAP@0.5", "mAR@0.25", "mAR@0.5"):
        assert out[k] == pytest.approx(1.0)
    assert out["AP@0.5"] == {0: pytest.approx(1.0), 1: pytest.approx(1.0)}


def test_detection_duplicate_lowers_precision():
    # GT A, B. Detections: A (.9) TP, A again (.8) FP (its best GT is taken), B (.7) TP.
    # rec [.5,.5,1], prec [1,.5,2/3] -> AP = 5/6, AR = 1
    gts = [scene_gt([box(0), box(5)], [0, 0])]
    preds = [scene_pred([box(0), box(0), box(5)], [0.9, 0.8, 0.7], [0, 0, 0])]
    out = detection_map(preds, gts)
    assert out["AP@0.25"][0] == pytest.approx(5 / 6) and out["AP@0.5"][0] == pytest.approx(5 / 6)
    assert out["AR@0.5"][0] == pytest.approx(1.0)


def test_detection_argmax_gt_already_taken_is_fp():
    # A=(0,..), B=(0.2,..). d1 = A (.9) -> TP A. d2 = (0.05,..): IoU(A) = .95/1.05, IoU(B) = .85/1.15 (> .5
    # too), but its argmax A is taken -> FP (mmdet3d does not fall back to B). d3 = B -> TP.
    # tp [1,0,1] -> AP = 5/6 (a fallback would give tp [1,1,0] and AP = 1).
    gts = [scene_gt([box(0), box(0.2)], [0, 0])]
    preds = [scene_pred([box(0), box(0.05), box(0.2)], [0.9, 0.8, 0.7], [0, 0, 0])]
    assert detection_map(preds, gts)["AP@0.5"][0] == pytest.approx(5 / 6)


def test_detection_pools_scenes_and_never_crosses_them():
    # scene 0 GT A at x=0, scene 1 GT B at x=5. Detections by score: scene-1 box at x=0 (.9) FP (no GT there
    # in scene 1), scene-0 A (.8) TP, scene-1 B (.7) TP: rec [0,.5,1], prec [0,.5,2/3] -> AP = 2/3.
    gts = [scene_gt([box(0)], [0]), scene_gt([box(5)], [0])]
    preds = [scene_pred([box(0)], [0.8], [0]), scene_pred([box(0), box(5)], [0.9, 0.7], [0, 0])]
    out = detection_map(preds, gts)
    assert out["AP@0.25"][0] == pytest.approx(2 / 3) and out["AR@0.25"][0] == pytest.approx(1.0)


def test_detection_strict_threshold():
    # GT 2x1x1 around the origin, prediction the unit cube inside it: IoU = 1/2 exactly -> FP at 0.5.
    # GT 4x1x1 with the same prediction: IoU = 1/4 exactly -> FP at 0.25.
    gts = [scene_gt([box(0, dx=2)], [0]), scene_gt([box(0, dx=4)], [1])]
    preds = [scene_pred([box(0)], [0.9], [0]), scene_pred([box(0)], [0.9], [1])]
    out = detection_map(preds, gts, iou_thresholds=(0.25, 0.5, 0.2))
    assert out["AP@0.25"] == {0: 1.0, 1: 0.0}
    assert out["AP@0.5"] == {0: 0.0, 1: 0.0}
    assert out["AP@0.2"] == {0: 1.0, 1: 1.0}


def test_detection_missing_classes_and_empty():
    gts = [scene_gt([box(0), box(4)], [0, 1])]
    # class 1 never predicted -> AP 0; class 2 predicted but absent from GT -> NaN
    preds = [scene_pred([box(0), box(8)], [0.9, 0.8], [0, 2])]
    out = detection_map(preds, gts, class_names=("chair", "table", "sofa"))
    assert out["AP@0.25"]["chair"] == 1.0 and out["AP@0.25"]["table"] == 0.0
    assert math.isnan(out["AP@0.25"]["sofa"]) and math.isnan(out["AR@0.25"]["sofa"])
    assert math.isnan(out["mAP@0.25"])                                   # np.mean, as mmdet3d
    nan_out = detection_map(preds, gts, nan_mean=True)
    assert nan_out["mAP@0.25"] == pytest.approx(0.5) and nan_out["mAR@0.25"] == pytest.approx(0.5)
    none = detection_map([scene_pred([], [], [])], gts)
    assert none["mAP@0.5"] == 0.0 and none["AP@0.5"] == {0: 0.0, 1: 0.0}
    empty = detection_map([scene_pred([], [], [])], [scene_gt([], [])])
    assert math.isnan(empty["mAP@0.25"]) and empty["AP@0.25"] == {}


def test_detection_torch_inputs_and_errors():
    gts = [{"boxes": torch.tensor([box(0)]), "labels": torch.tensor([3])}]
    preds = [{"boxes": torch.tensor([box(0.1)]), "scores": torch.tensor([0.5]), "labels": torch.tensor([3])}]
    assert detection_map(preds, gts)["AP@0.5"] == {3: pytest.approx(1.0)}
    with pytest.raises(ValueError, match="scenes"):
        detection_map(preds, gts + gts)
    with pytest.raises(ValueError, match="boxes"):
        detection_map([scene_pred([box(0)], [0.5], [0]) | {"boxes": np.zeros((1, 7))}], gts)
    with pytest.raises(ValueError, match="differ in length"):
        detection_map([scene_pred([box(0)], [0.5, 0.4], [0])], gts)


# ----------------------------------------------------------------------------- layout F1

def room(w=4.0, d=3.0, h=2.5):
    """Closed rectangular room: 4 walls [4,4,3] (a->b clockwise seen from above, centroid on the right),
    floor and ceiling quads [2,4,3]."""
    c = np.array([[0, 0], [0, d], [w, d], [w, 0]], dtype=np.float64)
    walls = []
    for i in range(4):
        a, b = c[i], c[(i + 1) % 4]
        walls.append([[*a, 0], [*b, 0], [*a, h], [*b, h]])
    floor = [[*c[0], 0], [*c[1], 0], [*c[3], 0], [*c[2], 0]]
    ceil = [[*p[:2], h] for p in floor]
    return np.array(walls), np.array([floor, ceil])


def layout_gt(walls, horizontal, n=None):
    return {"walls": walls, "horizontal": horizontal,
            "n_quads_eval": len(walls) + len(horizontal) if n is None else n}


@pytest.mark.parametrize("rule", ["tun3d", "pq"])
def test_layout_perfect(rule):
    walls, hor = room()
    out = layout_f1([{"walls": walls}], [layout_gt(walls, hor)], rule=rule)
    # 4 walls + ceiling + floor = 6 TP of 6
    assert (out["tp"], out["fp"], out["npos"]) == (6, 0, 6)
    assert out["precision"] == 1.0 and out["recall"] == 1.0 and out["f1"] == pytest.approx(1.0)
    out = layout_f1([{"walls": walls}], [layout_gt(walls, hor)], rule=rule, count_floor_and_ceiling=False)
    # P = 1, R = 4/6 -> F1 = 2 * (2/3) / (5/3) = 0.8
    assert out["tp"] == 4 and out["f1"] == pytest.approx(0.8)


def test_layout_corner_order_and_duplicates():
    walls, hor = room()
    gt = [layout_gt(walls, hor)]
    swapped = walls[:, [1, 0, 3, 2]]                    # same quads walked b->a
    assert layout_f1([{"walls": swapped}], gt)["tp"] == 6
    pq = layout_f1([{"walls": swapped}], gt, rule="pq")  # index-wise: walls fail, floor/ceiling still match
    assert (pq["tp"], pq["fp"]) == (2, 4) and pq["f1"] == pytest.approx(1 / 3)
    dup = np.concatenate([walls, walls[:1]])
    out = layout_f1([{"walls": dup}], gt)               # one-to-one: the copy is an FP
    assert (out["tp"], out["fp"]) == (6, 1) and out["f1"] == pytest.approx(12 / 13)
    out = layout_f1([{"walls": dup}], gt, rule="pq")    # PQ: a GT can be matched twice, recall 7/6
    assert (out["tp"], out["fp"]) == (7, 0) and out["recall"] == pytest.approx(7 / 6)


def test_layout_threshold_is_inclusive():
    walls, hor = room()
    moved = walls + np.array([0.375, 0.0, 0.0])         # every corner moves exactly 3/8 m
    gt = [layout_gt(walls, hor)]
    assert layout_f1([{"walls": moved}], gt, dist_threshold=0.375)["tp"] == 6
    assert layout_f1([{"walls": moved}], gt, dist_threshold=0.37)["tp"] == 0


def test_layout_floor_ceiling_need_four_unique_corners():
    walls, hor = room()
    gt = [layout_gt(walls, hor)]
    three = layout_f1([{"walls": walls[:3]}], gt)       # corners of 3 walls of a loop: 4 unique
    assert (three["tp"], three["fp"]) == (5, 0)
    two = layout_f1([{"walls": walls[:2]}], gt)         # 3 unique corners: no floor/ceiling credit
    assert (two["tp"], two["fp"]) == (2, 0) and two["recall"] == pytest.approx(2 / 6)
    assert layout_f1([{"walls": np.zeros((0, 4, 3))}], gt)["f1"] == 0.0


def test_layout_first_gt_in_list_order_wins():
    g0 = np.array([[0, 0, 0], [4, 0, 0], [0, 0, 2], [4, 0, 2]], dtype=np.float64)
    g1 = g0 + [0, 0.3, 0]
    preds = [{"walls": np.stack([g0 + [0, 0.2, 0], g1 + [0, 0.35, 0]])}]
    # p0 is within 0.4 of both; it takes the first listed GT (not the nearest), p1 only fits g1
    ordered = layout_f1(preds, [layout_gt(np.stack([g0, g1]), np.zeros((0, 4, 3)))], count_floor_and_ceiling=False)
    assert (ordered["tp"], ordered["fp"]) == (2, 0)
    flipped = layout_f1(preds, [layout_gt(np.stack([g1, g0]), np.zeros((0, 4, 3)))], count_floor_and_ceiling=False)
    assert (flipped["tp"], flipped["fp"]) == (1, 1)


def test_layout_rules_agree_without_duplicates_or_reordering():
    rng = np.random.default_rng(0)
    preds, gts = [], []
    for s in range(3):
        walls, hor = room(4 + s, 3 + s)
        jitter = rng.uniform(-0.1, 0.1, size=walls.shape)   # corners move <= 0.18 m; copies stay < 0.4 apart
        diagonal = walls[:1, [0, 0, 2, 2]].copy()          # room corner 0 -> corner 2: matches no wall and
        diagonal[0, [1, 3]] = walls[1, [1, 3]]             # adds no new corner to the floor/ceiling sets
        preds.append({"walls": np.concatenate([walls[: 2 + s] + jitter[: 2 + s], diagonal])})
        gts.append(layout_gt(walls, hor, n=7))             # n_quads_eval may exceed G + H
    a, b = layout_f1(preds, gts), layout_f1(preds, gts, rule="pq")
    assert a == b
    # walls 2+3+4 = 9 TP, 3 FP; floor/ceiling: scenes 1, 2 have >= 3 walls -> 4 more TP; npos 21
    assert (a["tp"], a["fp"], a["npos"]) == (13, 3, 21)
    assert a["f1"] == pytest.approx(2 * (13 / 16) * (13 / 21) / (13 / 16 + 13 / 21))


def test_layout_skip_empty_and_errors():
    walls, hor = room()
    preds = [{"walls": walls}, {"walls": walls}]
    gts = [layout_gt(walls, hor), {"walls": np.zeros((0, 4, 3)), "n_quads_eval": 0}]
    assert layout_f1(preds, gts)["fp"] == 0
    kept = layout_f1(preds, gts, skip_empty=False)
    assert (kept["tp"], kept["fp"], kept["npos"]) == (6, 4, 6)
    with pytest.raises(ValueError, match="rule"):
        layout_f1(preds, gts, rule="iou")
    with pytest.raises(ValueError, match="walls"):
        layout_f1([{"walls": np.zeros((2, 3))}], gts[:1])
    assert math.isnan(layout_f1([], [])["f1"])


# ----------------------------------------------------------------------------- Structured3D F1

def wall_x(x0, x1, y=0.0, z0=0.0, z1=2.0):
    """Vertical quad in the plane y = const spanning [x0, x1] x [z0, z1]."""
    return np.array([[x0, y, z0], [x1, y, z0], [x0, y, z1], [x1, y, z1]], dtype=np.float64)


def rotate_z(q, deg):
    t = math.radians(deg)
    r = np.array([[math.cos(t), -math.sin(t), 0], [math.sin(t), math.cos(t), 0], [0, 0, 1]])
    return q @ r.T


def thin_quad_iou(p, g):
    return float(thin_quad_ious(p[None], g[None])[0, 0])


def test_thin_quad_iou_hand():
    g = wall_x(0, 4)
    assert thin_quad_iou(g, g) == pytest.approx(1.0)
    assert thin_quad_iou(wall_x(2, 6), g) == pytest.approx(4 / 12)   # overlap 2x2, union 12
    assert thin_quad_iou(wall_x(1, 5), g) == pytest.approx(6 / 10)
    assert thin_quad_iou(wall_x(5, 7), g) == 0.0
    assert thin_quad_iou(wall_x(0, 4)[[1, 0, 3, 2]], g) == pytest.approx(1.0)   # walked the other way
    # pred normal (b-a) x (b_top-a) = -y: the signed distance of g from pred is (g0 - p0) . (-y)
    assert thin_quad_iou(wall_x(0, 4, y=0.1), g) == pytest.approx(1.0)   # distance 0.1 < 0.2
    assert thin_quad_iou(wall_x(0, 4, y=0.3), g) == 0.0                   # distance 0.3
    assert thin_quad_iou(wall_x(0, 4, y=-0.3), g) == pytest.approx(1.0)  # distance -0.3: SpatialLM's signed test
    assert thin_quad_iou(rotate_z(g, 10), g) == 0.0                       # not parallel within 5 deg
    assert thin_quad_iou(rotate_z(g, 3), g) > 0.9
    assert thin_quad_iou(wall_x(1, 1), g) == 0.0                          # degenerate
    # the batched matrix equals the pairwise values
    preds = np.stack([wall_x(2, 6), wall_x(0, 4, y=0.3), rotate_z(g, 3), wall_x(1, 1)])
    gts = np.stack([g, wall_x(1, 5), rotate_z(g, 90)])
    expected = [[thin_quad_iou(p, q) for q in gts] for p in preds]
    np.testing.assert_array_equal(thin_quad_ious(preds, gts), expected)
    assert thin_quad_ious(preds, np.zeros((0, 4, 3))).shape == (4, 0)


def test_structured3d_perfect_and_partial():
    walls = np.stack([wall_x(0, 4), rotate_z(wall_x(0, 3), 90)])
    doors = wall_x(1, 2, z1=2.0)[None]
    wins = wall_x(2.5, 3.5, z0=1.0)[None]
    gt = {"walls": walls, "doors": doors, "windows": wins}
    out = structured3d_f1([gt], [gt])
    for thr in ("0.25", "0.5"):
        assert out[f"F1@{thr}"] == {"wall": 1.0, "door": 1.0, "window": 1.0, "overall": 1.0}
    # pred window shifted 2/3 of its width: IoU (1/3)/(5/3) = 0.2 -> missed at both; wall shifted by 2: IoU 1/3
    pred = {"walls": np.stack([wall_x(2, 6), walls[1]]), "doors": doors,
            "windows": wall_x(3 + 1 / 6, 4 + 1 / 6, z0=1.0)[None]}
    out = structured3d_f1([pred], [gt])
    assert out["F1@0.25"] == pytest.approx({"wall": 1.0, "door": 1.0, "window": 0.0, "overall": 2 / 3})
    # at 0.5 the shifted wall misses: P = R = 1/2
    assert out["F1@0.5"] == pytest.approx({"wall": 0.5, "door": 1.0, "window": 0.0, "overall": 0.5})
    assert out["P@0.5"]["wall"] == pytest.approx(0.5) and out["R@0.5"]["wall"] == pytest.approx(0.5)


def test_structured3d_hungarian_beats_greedy():
    g0, g1 = wall_x(0, 2), wall_x(1.5, 3.5)
    p0, p1 = wall_x(0.4, 2.4), wall_x(0, 2)
    # IoU p0-g0 = 1.6/2.4, p0-g1 = 0.9/3.1 (> .25), p1-g0 = 1, p1-g1 = 0.5/3.5 (< .25)
    # 0.25: assignment p0-g1, p1-g0 -> 2 TP (greedy p0-g0 would leave p1 unmatched). 0.5: only one pair -> P=R=1/2
    out = structured3d_f1([{"walls": np.stack([p0, p1])}], [{"walls": np.stack([g0, g1])}])
    assert out["F1@0.25"]["wall"] == pytest.approx(1.0)
    assert out["F1@0.5"]["wall"] == pytest.approx(0.5)


def test_structured3d_scene_mean_and_masking():
    a, b = wall_x(0, 4), wall_x(0, 4, y=3)
    door = wall_x(1, 2)[None]
    # scene A: wall F1 1; door 1 pred / 0 GT -> F1 0; window none -> masked
    # scene B: walls 1 of 2 found -> P 1, R 1/2, F1 2/3; door perfect; window perfect
    preds = [{"walls": a[None], "doors": door}, {"walls": a[None], "doors": door, "windows": door}]
    gts = [{"walls": a[None]}, {"walls": np.stack([a, b]), "doors": door, "windows": door}]
    out = structured3d_f1(preds, gts, thresholds=(0.5,))
    expected = {"wall": (1 + 2 / 3) / 2, "door": 0.5, "window": 1.0}
    expected["overall"] = sum(expected.values()) / 3
    assert out["F1@0.5"] == pytest.approx(expected)
    assert set(out) == {"F1@0.5", "P@0.5", "R@0.5"}
    only_walls = structured3d_f1([{"walls": a[None]}], [{"walls": a[None]}])["F1@0.25"]
    assert math.isnan(only_walls["door"]) and only_walls["overall"] == 1.0
    with pytest.raises(ValueError, match="scenes"):
        structured3d_f1(preds, gts[:1])


def test_thin_boxes_to_quads():
    quads = thin_boxes_to_quads(np.array([[1, 2, 1, 0.1, 0.8, 2], [0, 0, 1.5, 1.2, 0.2, 1]]))
    np.testing.assert_allclose(quads[0], [[1, 1.6, 0], [1, 2.4, 0], [1, 1.6, 2], [1, 2.4, 2]])
    np.testing.assert_allclose(quads[1], [[-0.6, 0, 1], [0.6, 0, 1], [-0.6, 0, 2], [0.6, 0, 2]])


def _iou_numpy(a, b):
    lo = np.maximum(a[:3] - a[3:] / 2, b[:3] - b[3:] / 2)
    hi = np.minimum(a[:3] + a[3:] / 2, b[:3] + b[3:] / 2)
    inter = np.prod(np.clip(hi - lo, 0, None))
    return inter / (np.prod(a[3:]) + np.prod(b[3:]) - inter)


def _reference_ap(preds, gts, c, thr):
    """Slow per-class AP: AP = sum over TP ranks k of (1/npos) * max precision at ranks >= k."""
    dets = sorted(((p["scores"][k], s, p["boxes"][k]) for s, p in enumerate(preds)
                   for k in range(len(p["labels"])) if p["labels"][k] == c), key=lambda d: -d[0])
    npos = sum(int((g["labels"] == c).sum()) for g in gts)
    taken, hits = set(), []
    for _, s, b in dets:
        gt_c = gts[s]["boxes"][gts[s]["labels"] == c]
        ious = [_iou_numpy(b, g) for g in gt_c]
        j = int(np.argmax(ious)) if ious else -1
        hit = j >= 0 and ious[j] > thr and (s, j) not in taken
        taken |= {(s, j)} if hit else set()
        hits.append(hit)
    precision = np.cumsum(hits) / np.arange(1, len(hits) + 1)
    return sum(precision[k:].max() / npos for k in range(len(hits)) if hits[k])


def test_detection_matches_slow_reference_on_random_scenes():
    rng = np.random.default_rng(3)
    preds, gts = [], []
    for _ in range(4):
        g = rng.integers(1, 7)
        gb = np.c_[rng.uniform(0, 5, (g, 3)), rng.uniform(0.3, 1.5, (g, 3))]
        gl = rng.integers(0, 3, g)
        keep = rng.uniform(size=g) < 0.8
        jitter = np.c_[rng.normal(0, 0.15, (g, 3)), rng.normal(0, 0.1, (g, 3))]
        extra = rng.integers(0, 4)
        noise = np.c_[rng.uniform(0, 5, (extra, 3)), rng.uniform(0.3, 1.5, (extra, 3))]
        pb = np.concatenate([(gb + jitter)[keep], gb[:1] + 0.05, noise])
        pb[:, 3:] = np.abs(pb[:, 3:]) + 0.05
        pl = np.concatenate([gl[keep], gl[:1], rng.integers(0, 3, extra)])
        preds.append({"boxes": pb, "scores": rng.uniform(size=len(pb)), "labels": pl})
        gts.append({"boxes": gb, "labels": gl})
    out = detection_map(preds, gts, iou_thresholds=(0.25, 0.5))
    classes = sorted(set(np.concatenate([g["labels"] for g in gts])))
    assert sorted(out["AP@0.5"]) == classes
    for thr in (0.25, 0.5):
        for c in classes:
            assert out[f"AP@{thr:g}"][c] == pytest.approx(_reference_ap(preds, gts, c, thr), abs=1e-12)
    assert 0.0 < out["mAP@0.5"] < out["mAP@0.25"] <= 1.0

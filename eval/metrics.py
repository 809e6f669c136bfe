"""Evaluation metrics of TUN3D: detection mAP, ScanNet/S3DIS layout F1, Structured3D layout F1.

They follow the released evaluators (mmdet3d/TUN3D ``indoor_eval.py``, SpatialLM ``eval.py`` as
copied into TUN3D's ``spatial_lm_eval.py``); departures are named in each docstring. Inputs are
numpy arrays or torch tensors (any device); everything is computed in float64 numpy on the CPU.
"""
import math

import numpy as np
import torch
from scipy.optimize import linear_sum_assignment
from shapely.geometry import Polygon

import kernels
from tun3d.io.arrays import as_array

STRUCTURED3D_CLASSES = ("wall", "door", "window")


def _key(thr):
    return f"{float(thr):g}"


def _mean(values, nan_mean):
    values = np.asarray(list(values), dtype=np.float64)
    if nan_mean:
        values = values[~np.isnan(values)]
    return float(values.mean()) if values.size else float("nan")


def voc_ap(recall, precision):
    """VOC all-point ("area") average precision of a PR curve: recall, precision [K] -> float."""
    mrec = np.concatenate([[0.0], recall, [1.0]])
    mpre = np.concatenate([[0.0], precision, [0.0]])
    mpre = np.maximum.accumulate(mpre[::-1])[::-1]   # precision envelope, monotone from the right
    steps = np.nonzero(mrec[1:] != mrec[:-1])[0]
    return float(np.sum((mrec[steps + 1] - mrec[steps]) * mpre[steps + 1]))


def detection_map(preds, gts, iou_thresholds=(0.25, 0.5), class_names=None, nan_mean=False):
    """Indoor 3D detection mAP (mmdet3d ``indoor_eval``) of axis-aligned boxes.

    preds: list (one per scene) of dicts ``boxes [K,6]`` (cx,cy,cz,dx,dy,dz, metres), ``scores [K]``,
    ``labels [K]``; gts: list of dicts ``boxes [G,6]``, ``labels [G]``. For every class (those in GT
    or predictions), detections of all scenes are pooled and sorted by descending score (stable
    sort; mmdet3d's is unstable); each takes its scene's GT of that class with the highest 3D IoU and
    is a TP iff that IoU > threshold (strict) and that GT is not matched yet. AP is VOC all-point;
    a GT class without predictions gets AP = AR = 0, a predicted class without GT gets NaN.

    Returns ``{"mAP@0.25", "mAR@0.25", "AP@0.25": {key: ap}, "AR@0.25": {key: last recall}, ...}``
    for every threshold; keys are the int labels, or ``class_names[label]`` when given. The means use
    ``np.mean`` (mmdet3d; NaN if any class is NaN) or, with ``nan_mean=True``, NaN-mean (TUN3D).
    """
    if len(preds) != len(gts):
        raise ValueError(f"preds has {len(preds)} scenes but gts has {len(gts)}")
    thresholds = [float(t) for t in iou_thresholds]
    scenes = []
    for i, (pred, gt) in enumerate(zip(preds, gts)):
        pb = as_array(pred["boxes"], f"preds[{i}]['boxes']", np.float64, (6,))
        ps = as_array(pred["scores"], f"preds[{i}]['scores']", np.float64, ())
        pl = as_array(pred["labels"], f"preds[{i}]['labels']", np.int64, ())
        gb = as_array(gt["boxes"], f"gts[{i}]['boxes']", np.float64, (6,))
        gl = as_array(gt["labels"], f"gts[{i}]['labels']", np.int64, ())
        if not len(pb) == len(ps) == len(pl):
            raise ValueError(f"preds[{i}]: boxes, scores and labels differ in length")
        if len(gb) != len(gl):
            raise ValueError(f"gts[{i}]: boxes and labels differ in length")
        scenes.append((pb, ps, pl, gb, gl))
    classes = sorted({int(c) for s in scenes for c in np.concatenate([s[2], s[4]])})

    out = {}
    per_class = {thr: ({}, {}) for thr in thresholds}   # thr -> (AP, AR)
    for c in classes:
        scores, rows = [], []                           # rows: (scene, IoU with the scene's class-c GT)
        npos = 0
        for s, (pb, ps, pl, gb, gl) in enumerate(scenes):
            gc, pc = gb[gl == c], pl == c
            npos += len(gc)
            if not pc.any():
                continue
            iou = kernels.box_iou(torch.from_numpy(pb[pc]), torch.from_numpy(gc), mode="3d").numpy()
            scores.append(ps[pc])
            rows.extend((s, row) for row in iou)
        key = class_names[c] if class_names is not None else c
        if not rows:                                    # GT class that nobody predicted
            for ap, ar in per_class.values():
                ap[key], ar[key] = 0.0, 0.0
            continue
        order = np.argsort(-np.concatenate(scores), kind="stable")
        tp = np.zeros((len(thresholds), len(order)))
        matched = {thr: set() for thr in thresholds}    # (scene, gt index) already taken
        for d, idx in enumerate(order):
            s, row = rows[idx]
            if not len(row):
                continue                                # no GT of this class in the scene: FP
            j = int(np.argmax(row))
            for t, thr in enumerate(thresholds):
                if row[j] > thr and (s, j) not in matched[thr]:
                    tp[t, d] = 1.0
                    matched[thr].add((s, j))
        for t, thr in enumerate(thresholds):
            ctp = np.cumsum(tp[t])
            cfp = np.arange(1, len(order) + 1) - ctp
            if npos == 0:                               # predicted class absent from GT
                ap_value = ar_value = float("nan")
            else:
                recall = ctp / npos
                precision = ctp / np.maximum(ctp + cfp, np.finfo(np.float64).eps)
                ap_value, ar_value = voc_ap(recall, precision), float(recall[-1])
            per_class[thr][0][key], per_class[thr][1][key] = ap_value, ar_value

    for thr, (ap, ar) in per_class.items():
        k = _key(thr)
        out[f"mAP@{k}"] = _mean(ap.values(), nan_mean)
        out[f"mAR@{k}"] = _mean(ar.values(), nan_mean)
        out[f"AP@{k}"], out[f"AR@{k}"] = ap, ar
    return out


def _corners_match(pred, gt, thr):
    """Order-invariant test: each of pred's 4 corners, in turn, takes the first still-free corner of
    gt within `thr` (3D distance, inclusive) -> bool (TUN3D ``compute_correctness``)."""
    dist = np.linalg.norm(pred[:, None, :] - gt[None, :, :], axis=-1)   # [4,4]
    free = np.ones(len(gt), dtype=bool)
    for i in range(len(pred)):
        hits = np.nonzero(free & (dist[i] <= thr))[0]
        if not len(hits):
            return False
        free[hits[0]] = False
    return True


def _unique_corners(quads, which, thr):
    """Corners quads[:, which] in order, dropping any within `thr` of one already kept -> [U,3]."""
    kept = []
    for corner in quads[:, which].reshape(-1, 3):
        if not any(np.linalg.norm(corner - k) <= thr for k in kept):
            kept.append(corner)
    return np.asarray(kept).reshape(-1, 3)


def layout_f1(preds, gts, dist_threshold=0.4, rule="tun3d", count_floor_and_ceiling=True,
              skip_empty=True):
    """ScanNet/S3DIS wall-quad precision, recall and F1, micro-accumulated over scenes.

    preds: list of dicts ``walls [P,4,3]`` in descending score order (post-NMS); gts: list of dicts
    ``walls [G,4,3]``, ``horizontal [H,4,3]`` (floor/ceiling) and ``n_quads_eval`` (all annotated
    polygons; default G + H). A predicted quad matches a GT quad when all 4 corners lie within
    `dist_threshold` metres of GT corners:
      - ``rule="tun3d"`` (TUN3D): order-invariant corner pairing, one-to-one (a matched GT quad is
        removed; a prediction takes the first matching GT in list order);
      - ``rule="pq"`` (PQ-Transformer): corner i against corner i, and a GT quad may be matched
        by several predictions.
    With ``count_floor_and_ceiling``, the unique predicted top corners (and bottom corners), deduped
    at `dist_threshold`, earn one extra TP each when there are exactly 4 of them and they match a
    GT horizontal quad order-invariantly (no FP otherwise; the same for both rules).
    recall = tp / sum(n_quads_eval); precision = tp / (tp + fp); ``skip_empty`` leaves out scenes
    whose GT has no walls and ``n_quads_eval == 0`` (scenes without a layout annotation).

    Returns ``{"precision", "recall", "f1", "tp", "fp", "npos"}`` (recall, f1 NaN if npos = 0).
    """
    if rule not in ("tun3d", "pq"):
        raise ValueError(f"rule must be 'tun3d' or 'pq', got {rule!r}")
    if len(preds) != len(gts):
        raise ValueError(f"preds has {len(preds)} scenes but gts has {len(gts)}")
    thr = float(dist_threshold)
    tp = fp = npos = 0
    for i, (pred, gt) in enumerate(zip(preds, gts)):
        quads = as_array(pred["walls"], f"preds[{i}]['walls']", np.float64, (4, 3))
        remaining = list(as_array(gt["walls"], f"gts[{i}]['walls']", np.float64, (4, 3)))
        horizontal = as_array(gt.get("horizontal"), f"gts[{i}]['horizontal']",
                            np.float64, (4, 3))
        n_eval = int(gt.get("n_quads_eval", len(remaining) + len(horizontal)))
        if skip_empty and not remaining and n_eval == 0:
            continue
        npos += n_eval
        for quad in quads:
            if rule == "pq":
                hit = any(np.all(np.linalg.norm(quad - g, axis=-1) <= thr) for g in remaining)
            else:
                k = next((k for k, g in enumerate(remaining) if _corners_match(quad, g, thr)), None)
                hit = k is not None
                if hit:
                    del remaining[k]
            tp, fp = tp + hit, fp + (not hit)
        if count_floor_and_ceiling:
            for which in ((2, 3), (0, 1)):               # ceiling, then floor
                corners = _unique_corners(quads, list(which), thr)
                if len(corners) == 4 and any(_corners_match(corners, h, thr) for h in horizontal):
                    tp += 1
    precision = tp / max(tp + fp, 1e-6)
    recall = tp / npos if npos else float("nan")
    f1 = 2.0 * precision * recall / max(precision + recall, 1e-6) if npos else float("nan")
    return {"precision": precision, "recall": recall, "f1": f1, "tp": tp, "fp": fp, "npos": npos}


def _plane_candidates(pred, gt, parallel_deg, dist_tolerance):
    """SpatialLM's plane test for all pairs of cyclic quads pred [P,4,3], gt [G,4,3] -> bool [P,G]:
    parallel within `parallel_deg` and signed distance (g0 - p0) . n_p < `dist_tolerance`."""
    n1 = np.cross(pred[:, 1] - pred[:, 0], pred[:, 2] - pred[:, 0])
    n2 = np.cross(gt[:, 1] - gt[:, 0], gt[:, 2] - gt[:, 0])
    l1, l2 = np.linalg.norm(n1, axis=-1)[:, None], np.linalg.norm(n2, axis=-1)[None]
    valid = l1 * l2 > 1e-6
    sine = np.linalg.norm(np.cross(n1[:, None], n2[None]), axis=-1) / np.where(valid, l1 * l2, 1.0)
    dist = np.einsum("pgk,pk->pg", gt[None, :, 0] - pred[:, None, 0], n1) / np.where(l1 > 0, l1, 1.0)
    return valid & (sine < math.sin(math.radians(parallel_deg))) & (dist < dist_tolerance)


def _projected_iou(p, g):
    """IoU of cyclic quads p, g [4,3] projected onto g's in-plane basis (shapely polygons)."""
    u = (g[1] - g[0]) / np.linalg.norm(g[1] - g[0])
    v = (g[3] - g[0]) - np.dot(g[3] - g[0], u) * u
    basis = np.stack([u, v / np.linalg.norm(v)], axis=1)  # [3,2]
    poly_p, poly_g = Polygon((p - g[0]) @ basis), Polygon((g - g[0]) @ basis)
    if not poly_p.intersects(poly_g):
        return 0.0
    union = poly_p.union(poly_g).area
    return poly_p.intersection(poly_g).area / union if union > 0 else 0.0


def thin_quad_ious(pred, gt, parallel_deg=5.0, dist_tolerance=0.2):
    """SpatialLM's 2D IoU between quads pred [P,4,3] and gt [G,4,3] (project convention
    [a_b, b_b, a_t, b_t]) -> float [P,G].

    0 unless the planes are parallel within `parallel_deg` and the *signed* distance of gt's first
    corner from pred's plane (along pred's normal (b-a) x (b_top-a)) is < `dist_tolerance` (as in
    SpatialLM, not absolute); otherwise the IoU of both quads projected onto gt's in-plane basis.
    Degenerate (zero-area) quads give 0 (SpatialLM asserts instead).
    """
    p = np.asarray(pred, dtype=np.float64).reshape(-1, 4, 3)[:, [0, 1, 3, 2]]   # cyclic order
    g = np.asarray(gt, dtype=np.float64).reshape(-1, 4, 3)[:, [0, 1, 3, 2]]
    iou = np.zeros((len(p), len(g)))
    for i, j in zip(*np.nonzero(_plane_candidates(p, g, parallel_deg, dist_tolerance))):
        iou[i, j] = _projected_iou(p[i], g[j])
    return iou


def structured3d_f1(preds, gts, thresholds=(0.25, 0.5), parallel_deg=5.0, dist_tolerance=0.2):
    """Structured3D layout F1 (SpatialLM ``eval.py``) for walls, doors and windows.

    preds, gts: lists of dicts with ``walls``, ``doors``, ``windows`` quads [K,4,3] (missing = none).
    Per scene and class, pred/GT pairs get `thin_quad_ious`; pairs with IoU > thr cost -1, others 1e6;
    a Hungarian assignment (scipy) is made and TP = assigned pairs with IoU >= thr. Per-scene
    P = TP/#pred, R = TP/#GT (0 when the count is 0), F1 = 2PR/(P+R) (0 when P+R = 0); a class's
    score is the mean over scenes that have a prediction or a GT of it (NaN if none), and
    "overall" is the mean of the 3 class scores (ignoring NaN classes).

    Returns ``{"F1@0.25": {"wall", "door", "window", "overall"}, "P@0.25": {...}, "R@0.25": {...},
    ...}`` for every threshold.
    """
    if len(preds) != len(gts):
        raise ValueError(f"preds has {len(preds)} scenes but gts has {len(gts)}")
    thresholds = [float(t) for t in thresholds]
    stats = {(thr, c): [] for thr in thresholds for c in STRUCTURED3D_CLASSES}  # (P, R, F1) per scene
    for i, (pred, gt) in enumerate(zip(preds, gts)):
        for c in STRUCTURED3D_CLASSES:
            name = c + "s"
            pq = as_array(pred.get(name), f"preds[{i}][{name!r}]", np.float64, (4, 3))
            gq = as_array(gt.get(name), f"gts[{i}][{name!r}]", np.float64, (4, 3))
            if not len(pq) and not len(gq):
                continue                                # masked scene for this class
            iou = thin_quad_ious(pq, gq, parallel_deg, dist_tolerance)
            for thr in thresholds:
                tp = 0
                if iou.size:
                    rows, cols = linear_sum_assignment(np.where(iou > thr, -1.0, 1e6))
                    tp = int(np.sum(iou[rows, cols] >= thr))
                p = tp / len(pq) if len(pq) else 0.0
                r = tp / len(gq) if len(gq) else 0.0
                stats[thr, c].append((p, r, 2 * p * r / (p + r) if p + r > 0 else 0.0))
    out = {}
    for thr in thresholds:
        k = _key(thr)
        for m, metric in enumerate(("P", "R", "F1")):
            scores = {c: _mean((s[m] for s in stats[thr, c]), False) for c in STRUCTURED3D_CLASSES}
            scores["overall"] = _mean(scores.values(), True)
            out[f"{metric}@{k}"] = scores
    return out


def thin_boxes_to_quads(boxes):
    """Door/window AABBs [K,6] -> quads [K,4,3] in the box's mid-plane across its thinner horizontal
    axis (TUN3D's conversion of predicted door/window boxes for `structured3d_f1`)."""
    boxes = as_array(boxes, "boxes", np.float64, (6,))
    c, half = boxes[:, :3], boxes[:, 3:] / 2
    along = np.where(half[:, 0] >= half[:, 1], 0, 1)       # the wider horizontal axis
    u = np.zeros((len(boxes), 3))
    u[np.arange(len(boxes)), along] = half[np.arange(len(boxes)), along]
    z = np.zeros((len(boxes), 3))
    z[:, 2] = half[:, 2]
    return np.stack([c - u - z, c + u - z, c - u + z, c + u + z], axis=1)

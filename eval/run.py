"""Evaluate TUN3D: ``python -m eval.run --modality points|posed|unposed --dataset NAME [...]``.

Runs the whole pipeline per scene (reconstruction first for the image modalities), then prints a
table of per-class AP, mAP@0.25/0.5, layout F1 and per-stage timings, and writes ``metrics.json``,
``metrics.md`` and one prediction JSON per scene into ``--out``.

With no ``--data-root`` it evaluates the shipped demo model on freshly generated synthetic scenes
(a seed disjoint from the training scenes). Modalities:
  points   the dataset's point cloud;
  posed    RGB-D frames with their poses fused by TSDF (sensor depth: synthetic renders, ScanNet
           posed_images), or with ``--dust3r PATH`` DUSt3R pointmaps with the poses preset;
  unposed  images only: DUSt3R + global alignment + TSDF (needs ``--dust3r PATH``).

In metrics.json an AP of null (a dash in metrics.md) means no ground-truth object of that class
in the evaluated scenes; the class is left out of the mAP. Layout precision/recall/F1 are left out
(with a "layout" note) when no evaluated scene has ground-truth walls.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time

import numpy as np
import torch
from tqdm import tqdm

from eval.metrics import detection_map, layout_f1
from kernels.runtime import retain_freed_memory
from tun3d.predict import DEMO_CHECKPOINT, load_model, resolve_device  # noqa: F401 (re-exported)

MODALITIES = ("points", "posed", "unposed")


def _gather(items, world):
    if world == 1:
        return items
    gathered = [None] * world
    torch.distributed.all_gather_object(gathered, items)
    return [x for part in gathered for x in part]


def evaluate_scenes(model, scenes, class_names, rank=0, world=1, progress=True, on_prediction=None):
    """Predict every scene (this rank's shard: index % world == rank) and compute the metrics.

    Args:
        scenes: a sequence of scene dicts (a dataset) with "points" and ground truth.
        class_names: the dataset's classes (labels in scenes and predictions index them).
        on_prediction: optional callback ``(scene, pred, seconds)`` (e.g. to write files).

    Returns: {"mAP@0.25", "mAP@0.5", "AP@0.25": {name: ap} (every class, NaN without ground
    truth), "AP@0.5": {...}, "layout_precision", "layout_recall", "layout_f1" and
    "layout_f1_gt_walls" (the F1 of the ground-truth walls themselves: the metric's ceiling on these
    scenes, below 1 where floor/ceiling polygons are not 4-cornered) when any scene has walls,
    "n_scenes", "predict_ms"}.
    """
    preds, gts, times = [], [], []
    indices = range(rank, len(scenes), world)
    model.eval()
    for i in tqdm(indices, desc="evaluating", disable=not progress, file=sys.stdout, dynamic_ncols=True):
        scene = scenes[i]
        start = time.perf_counter()
        with torch.no_grad():
            pred = model.predict(scene["points"], dataset=scene.get("dataset"))
        seconds = time.perf_counter() - start
        pred = {k: v.detach().cpu().numpy() if isinstance(v, torch.Tensor) else v for k, v in pred.items()}
        if on_prediction is not None:
            on_prediction(scene, pred, seconds)
        preds.append(pred)
        gts.append({"boxes": scene["boxes"], "labels": scene["labels"], "walls": scene["walls"],
                    "horizontal": scene["horizontal"], "n_quads_eval": scene["n_quads_eval"]})
        times.append(seconds)
    preds, gts, times = _gather(preds, world), _gather(gts, world), _gather(times, world)
    det = detection_map(preds, gts, nan_mean=True)  # TUN3D averages over classes with nanmean
    result = {
        "n_scenes": len(preds),
        "mAP@0.25": float(det["mAP@0.25"]), "mAP@0.5": float(det["mAP@0.5"]),
        # every class, NaN where no scene has ground truth of it (detection_map leaves out classes
        # absent from both predictions and ground truth)
        "AP@0.25": {name: float(det["AP@0.25"].get(k, np.nan)) for k, name in enumerate(class_names)},
        "AP@0.5": {name: float(det["AP@0.5"].get(k, np.nan)) for k, name in enumerate(class_names)},
        "predict_ms": 1e3 * float(np.median(times)) if times else float("nan"),
    }
    with_layout = [(p, g) for p, g in zip(preds, gts) if len(g["walls"])]
    if with_layout:
        layout_gts = [g for _, g in with_layout]
        lay = layout_f1([p for p, _ in with_layout], layout_gts)
        ceiling = layout_f1([{"walls": g["walls"]} for g in layout_gts], layout_gts)
        result.update(layout_precision=float(lay["precision"]), layout_recall=float(lay["recall"]),
                      layout_f1=float(lay["f1"]), layout_f1_gt_walls=float(ceiling["f1"]))
    return result


def evaluate_model(model, datasets, max_scenes=None, rank=0, world=1, progress=True):
    """Validation during training: metrics per dataset, keys prefixed by the dataset name when
    there are several. Per-class AP dicts are left out (the training log holds scalars)."""
    out = {}
    for ds in datasets:
        scenes = ds if max_scenes is None else torch.utils.data.Subset(ds, range(min(max_scenes, len(ds))))
        metrics = evaluate_scenes(model, scenes, ds.classes, rank, world, progress)
        prefix = f"{ds.dataset}/" if len(datasets) > 1 else ""
        out.update({f"{prefix}{k}": v for k, v in metrics.items() if not isinstance(v, dict)})
    return out


def _percent(value) -> str:
    """0.123 -> '12.3'; None or NaN (no ground truth) -> '-'."""
    return "-" if value is None or value != value else f"{100 * value:.1f}"


def markdown_table(metrics: dict, title: str) -> str:
    """metrics (``evaluate_scenes`` + ``timings_ms``) -> a Markdown report: per-class AP table, then
    scenes, mAP, layout and median timings; '-' marks classes without ground truth."""
    lines = [f"## {title}", "", "| class | AP@0.25 | AP@0.5 |", "|---|---|---|"]
    for name, ap25 in metrics["AP@0.25"].items():
        lines.append(f"| {name} | {_percent(ap25)} | {_percent(metrics['AP@0.5'].get(name))} |")
    lines += ["", "| metric | value |", "|---|---|",
              f"| scenes | {metrics['n_scenes']} |",
              f"| mAP@0.25 | {100 * metrics['mAP@0.25']:.1f} |", f"| mAP@0.5 | {100 * metrics['mAP@0.5']:.1f} |"]
    for key in ("layout_precision", "layout_recall", "layout_f1"):
        if key in metrics:
            lines.append(f"| {key.replace('_', ' ')} | {_percent(metrics[key])} |")
    if "layout_f1_gt_walls" in metrics:
        lines.append(f"| layout f1 of the GT walls (the metric's ceiling) | {_percent(metrics['layout_f1_gt_walls'])} |")
    if "layout" in metrics:
        lines.append(f"| layout | {metrics['layout']} |")
    for key, value in metrics.get("timings_ms", {}).items():
        lines.append(f"| {key} (median ms/scene) | {value:.1f} |")
    return "\n".join(lines) + "\n"


def _json_safe(value):
    """NaN -> None (null) throughout nested dicts/lists, so metrics.json is strict JSON."""
    if isinstance(value, dict):
        return {k: _json_safe(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_json_safe(v) for v in value]
    if isinstance(value, float) and value != value:
        return None
    return value


# ----------------------------------------------------------------------------------------- CLI

def parse_args(argv=None):
    p = argparse.ArgumentParser(prog="python -m eval.run", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--modality", choices=MODALITIES, default="points",
                   help="input of the model: the point cloud, or a reconstruction from images (see above)")
    p.add_argument("--dataset", default="synthetic",
                   choices=("synthetic", "scannet", "s3dis", "structured3d", "arkitscenes"),
                   help="dataset (default synthetic; the others need --data-root)")
    p.add_argument("--data-root", default=None, help="dataset tree (default synthetic: generated)")
    p.add_argument("--split", default="val", help="dataset split (default val)")
    p.add_argument("--checkpoint", default=None, help="model file (default: the shipped demo model)")
    p.add_argument("--scenes", type=int, default=None, help="evaluate at most N scenes (synthetic default: 20)")
    p.add_argument("--seed", type=int, default=1_000_000, help="synthetic: seed of the first scene")
    p.add_argument("--out", default="runs/eval", help="folder for metrics and predictions")
    p.add_argument("--dust3r", default=None, help="DUSt3R checkpoint (image modalities)")
    p.add_argument("--frames", type=int, default=45, help="frames per scene for image modalities")
    p.add_argument("--device", default=None, help="cuda or cpu (default: cuda when available)")
    return p.parse_args(argv)


def main(argv=None):
    args = parse_args(argv)
    if args.scenes is not None and args.scenes < 1:
        sys.exit(f"error: --scenes must be >= 1, got {args.scenes}")
    if args.frames < 1:
        sys.exit(f"error: --frames must be >= 1, got {args.frames}")
    device = resolve_device(args.device)
    from eval.scenes import scene_source
    try:
        scenes, class_names, reconstruct = scene_source(args)
    except (FileNotFoundError, ValueError) as err:
        sys.exit(f"error: {err}")
    if len(scenes) == 0:
        sys.exit(f"error: no scenes to evaluate ({args.dataset}, split {args.split!r})")
    model = load_model(args.checkpoint, device)
    if device.type == "cpu":  # many predicts: reuse freed memory rather than fault pages in again
        retain_freed_memory()
    os.makedirs(os.path.join(args.out, "predictions"), exist_ok=True)
    from tun3d.io.export import to_json

    timings = {"reconstruction": [], "predict": []}

    class Reconstructed(torch.utils.data.Dataset):
        def __len__(self):
            return len(scenes)

        def __getitem__(self, i):
            scene = scenes[i]
            if reconstruct is not None:
                start = time.perf_counter()
                try:
                    scene = dict(scene, points=reconstruct(scene))
                except (FileNotFoundError, ValueError) as err:
                    sys.exit(f"error: {args.modality} reconstruction of scene {scene['name']!r}: {err}")
                timings["reconstruction"].append(time.perf_counter() - start)
            return scene

    def on_prediction(scene, pred, seconds):
        timings["predict"].append(seconds)
        to_json(pred, class_names, os.path.join(args.out, "predictions", f"{scene['name']}.json"))

    metrics = evaluate_scenes(model, Reconstructed(), class_names, on_prediction=on_prediction)
    metrics["timings_ms"] = {k: 1e3 * float(np.median(v)) for k, v in timings.items() if v}
    if "layout_f1" not in metrics:
        metrics["layout"] = "not evaluated: no scene has ground-truth walls"
    metrics.update(modality=args.modality, dataset=args.dataset, device=str(device))
    with open(os.path.join(args.out, "metrics.json"), "w") as f:
        json.dump(_json_safe(metrics), f, indent=1, allow_nan=False)
    table = markdown_table(metrics, f"{args.dataset}, {args.modality} ({device})")
    with open(os.path.join(args.out, "metrics.md"), "w") as f:
        f.write(table)
    print(table)
    print(f"wrote {args.out}/metrics.json, metrics.md and predictions/")


if __name__ == "__main__":
    main()

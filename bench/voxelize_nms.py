"""Time kernels.voxelize and kernels.nms_boxes against plain-torch peers, on CPU and (if present) GPU.

    python -m bench.voxelize_nms [--devices cpu cuda] [--repeats 10]

Peers: voxelize = floor + torch.unique(dim=0, return_inverse) + index_add_ mean;
NMS = torch IoU matrix + greedy loop over torch tensors (what one writes without a kernel).
"""
from __future__ import annotations

import argparse
import statistics

import torch

import kernels
from bench.timing import times_ms


def timed(fn, device, repeats):
    return statistics.median(times_ms(fn, device, repeats))


def torch_voxelize(points, voxel_size, features):
    cells = torch.floor(points / voxel_size).to(torch.int64)
    coords, inverse = torch.unique(cells, dim=0, return_inverse=True)
    counts = torch.bincount(inverse, minlength=len(coords)).unsqueeze(1)
    feats = torch.zeros(len(coords), features.shape[1], device=points.device).index_add_(0, inverse, features)
    return coords, feats / counts, inverse


def torch_nms(boxes, scores, iou_threshold):
    order = torch.argsort(scores, descending=True)
    iou = kernels.box_iou(boxes[order], boxes[order], "bev")
    suppressed = torch.zeros(len(order), dtype=torch.bool, device=boxes.device)
    keep = []
    for i in range(len(order)):
        if not bool(suppressed[i]):
            keep.append(i)
            suppressed |= iou[i] > iou_threshold
    return order[torch.tensor(keep, device=boxes.device)]


def scene_points(n, device, generator):
    """Surface-like cloud: points on the walls and floor of a 6 x 5 x 3 m room, ~ScanNet density."""
    face = torch.randint(0, 5, (n,), generator=generator)
    uv = torch.rand(n, 2, generator=generator)
    pts = torch.empty(n, 3)
    size = torch.tensor([6.0, 5.0, 3.0])
    for f, (a, b, fixed, value) in enumerate([(0, 1, 2, 0.0), (0, 2, 1, 0.0), (0, 2, 1, 5.0),
                                               (1, 2, 0, 0.0), (1, 2, 0, 6.0)]):
        m = face == f
        pts[m, a] = uv[m, 0] * size[a]
        pts[m, b] = uv[m, 1] * size[b]
        pts[m, fixed] = value
    return pts.to(device)


def main():
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--devices", nargs="+", default=["cpu", "cuda"] if torch.cuda.is_available() else ["cpu"])
    parser.add_argument("--repeats", type=int, default=10)
    args = parser.parse_args()
    gen = torch.Generator().manual_seed(0)
    rows = []
    for name in args.devices:
        device = torch.device(name)
        label = torch.cuda.get_device_name(device) if device.type == "cuda" else f"CPU ({torch.get_num_threads()} threads)"
        for n in (100_000, 1_000_000):
            pts = scene_points(n, device, gen)
            rgb = torch.rand(n, 3, generator=gen).to(device)
            ours = timed(lambda: kernels.voxelize(pts, 0.01, rgb), device, args.repeats)
            peer = timed(lambda: torch_voxelize(pts, 0.01, rgb), device, args.repeats)
            rows.append((label, f"voxelize {n:.0e} pts @1cm", ours, peer))
        for k in (1_000, 10_000):
            boxes = torch.cat([torch.rand(k, 3, generator=gen) * 8, torch.rand(k, 3, generator=gen) + 0.2], 1).to(device)
            scores = torch.rand(k, generator=gen).to(device)
            ours = timed(lambda: kernels.nms_boxes(boxes, scores, None, 0.5), device, args.repeats)
            peer = timed(lambda: torch_nms(boxes, scores, 0.5), device, max(1, args.repeats // 5))
            assert torch.equal(kernels.nms_boxes(boxes, scores, None, 0.5), torch_nms(boxes, scores, 0.5))
            rows.append((label, f"nms_boxes {k:.0e} boxes (bev)", ours, peer))
    print(f"| device | op | ours (ms) | plain torch (ms) | speed-up |\n|---|---|---|---|---|")
    for label, op, ours, peer in rows:
        print(f"| {label} | {op} | {ours:.2f} | {peer:.2f} | {peer / ours:.1f}x |")


if __name__ == "__main__":
    main()

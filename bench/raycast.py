"""Benchmark kernels.raycast and synthetic scene generation.

    python bench/raycast.py [--seed 0] [--repeats 5] [--peer-rays 2000]

Rows: a 640x480 ScanNet-intrinsics frame of a generated room rendered by the Warp BVH caster
(CPU, and CUDA when present), BVH build time, the same rays cast by a brute-force torch
ray-triangle peer (Moller-Trumbore over all triangles, on a subset of rays, reported per ray), and
the time to generate one scene with its point cloud (default knobs). Medians of ``--repeats`` runs.
"""
from __future__ import annotations

import argparse
import os
import sys
import time

import numpy as np
import torch

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from kernels.raycast import RayCaster  # noqa: E402
from tun3d.data.synthetic import SCANNET_K, SCANNET_SIZE, generate_scene, trajectory  # noqa: E402


def _sync(device):
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def _median_time(fn, device, repeats):
    fn()  # warm-up (compile, caches)
    _sync(device)
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        _sync(device)
        times.append(time.perf_counter() - start)
    return float(np.median(times))


def _torch_peer(tris, origins, dirs, chunk=256):
    """Brute-force closest hit t of each ray over all triangles (Moller-Trumbore in torch)."""
    v0, e1, e2 = tris[:, 0], tris[:, 1] - tris[:, 0], tris[:, 2] - tris[:, 0]
    out = []
    for o, d in zip(origins.split(chunk), dirs.split(chunk)):
        p = torch.cross(d[:, None], e2[None].expand(len(d), -1, -1), dim=-1)
        det = (e1[None] * p).sum(-1)
        inv = 1.0 / torch.where(det.abs() < 1e-12, torch.full_like(det, 1e-12), det)
        s = o[:, None] - v0[None]
        u = (s * p).sum(-1) * inv
        q = torch.cross(s, e1[None].expand_as(s), dim=-1)
        v = (d[:, None] * q).sum(-1) * inv
        t = (e2[None] * q).sum(-1) * inv
        ok = (u >= 0) & (v >= 0) & (u + v <= 1) & (t > 0) & (det.abs() >= 1e-12)
        out.append(torch.where(ok, t, torch.full_like(t, float("inf"))).min(1).values)
    return torch.cat(out)


def main():
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--peer-rays", type=int, default=400, help="rays the torch peer casts")
    args = parser.parse_args()

    scene = generate_scene(args.seed, with_points=False)
    mesh = scene["mesh"]
    pose = trajectory(scene, 10, seed=args.seed)[5].astype(np.float64)
    w, h = SCANNET_SIZE
    devices = [torch.device("cpu")] + ([torch.device("cuda")] if torch.cuda.is_available() else [])
    print(f"scene {scene['name']}: {len(mesh.faces)} triangles, frame {w}x{h} ({w * h} rays); "
          f"torch {torch.__version__}, {torch.get_num_threads()} CPU threads")
    print(f"{'what':<44} {'device':<6} {'time':>10} {'Mrays/s':>9}")
    rows = {}
    for device in devices:
        vertices = torch.tensor(mesh.vertices, dtype=torch.float32, device=device)
        faces = torch.tensor(mesh.faces, dtype=torch.int32, device=device)
        colors = torch.tensor(mesh.visual.face_colors[:, :3], device=device)
        build = _median_time(lambda: RayCaster(vertices, faces, colors), device, args.repeats)
        caster = RayCaster(vertices, faces, colors)
        frame = _median_time(lambda: caster.render(SCANNET_K, pose, w, h), device, args.repeats)
        rows[("warp", device.type)] = frame / (w * h)
        print(f"{'BVH build (RayCaster.__init__)':<44} {device.type:<6} {build * 1e3:>8.1f}ms")
        print(f"{'render 640x480 (Warp BVH)':<44} {device.type:<6} {frame * 1e3:>8.1f}ms "
              f"{w * h / frame / 1e6:>9.2f}")
        # the peer casts a random subset of the frame's rays against every triangle
        rng = np.random.default_rng(0)
        pix = rng.choice(w * h, size=min(args.peer_rays, w * h), replace=False)
        u, v = pix % w, pix // w
        d_cam = np.stack([(u - SCANNET_K[0, 2]) / SCANNET_K[0, 0], (v - SCANNET_K[1, 2]) / SCANNET_K[1, 1],
                          np.ones(len(pix))], 1)
        dirs = torch.tensor(d_cam @ pose[:3, :3].T, dtype=torch.float32, device=device)
        origins = torch.tensor(np.repeat(pose[None, :3, 3], len(pix), 0), dtype=torch.float32, device=device)
        tris = torch.tensor(mesh.triangles, dtype=torch.float32, device=device)
        peer = _median_time(lambda: _torch_peer(tris, origins, dirs), device, max(1, args.repeats // 2))
        rows[("peer", device.type)] = peer / len(pix)
        ref = _torch_peer(tris, origins, dirs).cpu().numpy()
        got = caster.render(SCANNET_K, pose, w, h)["depth"].cpu().numpy()[v, u]
        agree = np.mean(np.abs(np.where(np.isfinite(ref), ref, 0) - got) < 1e-3)
        print(f"{'torch brute force (per frame, extrapolated)':<44} {device.type:<6} "
              f"{peer / len(pix) * w * h * 1e3:>8.1f}ms {len(pix) / peer / 1e6:>9.2f}   "
              f"(depth agrees on {agree:.1%} of its rays)")
        print(f"{'  ratio peer / Warp per ray':<44} {device.type:<6} "
              f"{rows[('peer', device.type)] / rows[('warp', device.type)]:>9.1f}x")
    gen = _median_time(lambda: generate_scene(args.seed + 1), torch.device("cpu"), args.repeats)
    bare = _median_time(lambda: generate_scene(args.seed + 1, with_points=False), torch.device("cpu"),
                        args.repeats)
    n = len(generate_scene(args.seed + 1)["points"])
    print(f"{'generate_scene with points (default knobs)':<44} {'cpu':<6} {gen * 1e3:>8.1f}ms   ({n} points)")
    print(f"{'generate_scene, mesh + ground truth only':<44} {'cpu':<6} {bare * 1e3:>8.1f}ms")


if __name__ == "__main__":
    main()

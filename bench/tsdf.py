"""Time TSDF fusion (kernels.TSDFVolume) of RGB-D frames against a dense-grid torch TSDF.

    python -m bench.tsdf [--devices cpu cuda] [--frames 45] [--voxel 0.025] [--trunc 0.1]
                         [--seed 0] [--repeats 3]

Input: a synthetic room (tun3d.data.synthetic, seed ``--seed``) and ``--frames`` frames of
640x480 rendered along its walk (kernels.raycast), depth_trunc 3 m (TUN3D's settings).
Rows, per device: ``sparse`` = TSDFVolume (block hash, 8^3 blocks) fed frame by frame
(``integrate``), ``batched`` = the same volume fed all frames in one ``integrate_frames`` call
(32 frames a launch), and ``dense`` = the peer, a plain torch TSDF on the dense grid of the room's
bounding box, same rules (nearest pixel, projective sdf, running average, zero-crossing points).
Columns: integrate all frames, extract points, total (best of ``--repeats``, ms), points out, voxel
memory (MB), and the mean distance from each method's points to the other's (a sanity check that
both fused the same surface).
"""
from __future__ import annotations

import argparse
import time

import numpy as np
import torch

from kernels import TSDFVolume
from tun3d.data.synthetic import SCANNET_K, SCANNET_SIZE, generate_scene, render_frames, trajectory


class DenseTSDF:
    """The peer: a dense voxel grid over [lo, hi] (metres) fused with vectorised torch."""

    def __init__(self, lo, hi, voxel_size, sdf_trunc, device):
        self.voxel, self.trunc = voxel_size, sdf_trunc
        self.origin = torch.floor(torch.as_tensor(lo, dtype=torch.float64) / voxel_size).long()
        self.dims = tuple((torch.ceil(torch.as_tensor(hi, dtype=torch.float64) / voxel_size).long()
                           - self.origin + 1).tolist())
        axes = [(torch.arange(n, device=device) + int(o)).float() * voxel_size
                for n, o in zip(self.dims, self.origin)]
        self.points = torch.stack(torch.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)
        n = self.points.shape[0]
        self.tsdf = torch.zeros(n, device=device)
        self.weight = torch.zeros(n, device=device)
        self.rgb = torch.zeros(n, 3, device=device)

    def integrate(self, depth, color, K, cam2world, depth_trunc):
        """Project every voxel, then update the ones in front of valid depth (index_put on a subset)."""
        w2c = torch.linalg.inv(torch.as_tensor(cam2world, dtype=torch.float64)).float().to(depth.device)
        fx, fy, cx, cy = float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2])
        h, w = depth.shape
        pc = torch.addmm(w2c[:3, 3], self.points, w2c[:3, :3].T)
        z = pc[:, 2]
        u = pc[:, 0] / z * fx + cx
        v = pc[:, 1] / z * fy + cy
        idx = torch.nonzero((z > 0) & (u >= -0.5) & (v >= -0.5) & (u < w - 0.5) & (v < h - 0.5)).squeeze(1)
        pix = (torch.floor(v[idx] + 0.5).long() * w + torch.floor(u[idx] + 0.5).long())
        d = depth.reshape(-1).take(pix)
        sdf = d - z[idx]
        keep = torch.nonzero((d > 0) & (d <= depth_trunc) & (sdf >= -self.trunc)).squeeze(1)
        idx, pix = idx[keep], pix[keep]
        f = torch.clamp(sdf[keep] / self.trunc, max=1.0)
        w_old = self.weight[idx]
        w_new = w_old + 1
        self.tsdf[idx] = (self.tsdf[idx] * w_old + f) / w_new
        self.rgb[idx] = (self.rgb[idx] * w_old[:, None] + color.reshape(-1, 3)[pix].float()) / w_new[:, None]
        self.weight[idx] = w_new

    def extract_points(self, weight_threshold=1.0):
        t = self.tsdf.reshape(self.dims)
        wt = self.weight.reshape(self.dims)
        c = self.rgb.reshape(*self.dims, 3)
        p = self.points.reshape(*self.dims, 3)
        xyz, rgb = [], []
        for axis in range(3):
            n = self.dims[axis]
            f0, f1 = t.narrow(axis, 0, n - 1), t.narrow(axis, 1, n - 1)
            w0, w1 = wt.narrow(axis, 0, n - 1), wt.narrow(axis, 1, n - 1)
            m = ((w0 >= weight_threshold) & (w1 >= weight_threshold) & (f0.abs() < 1) & (f1.abs() < 1)
                 & ((f0 < 0) != (f1 < 0)))
            mu = (f0[m] / (f0[m] - f1[m]))[:, None]
            base = p.narrow(axis, 0, n - 1)[m]
            base[:, axis] += mu[:, 0] * self.voxel
            c0, c1 = c.narrow(axis, 0, n - 1)[m], c.narrow(axis, 1, n - 1)[m]
            xyz.append(base)
            rgb.append(torch.floor(c0 + mu * (c1 - c0) + 0.5).clamp(0, 255).to(torch.uint8))
        return torch.cat(xyz), torch.cat(rgb)

    @property
    def nbytes(self):
        return sum(x.numel() * x.element_size() for x in (self.tsdf, self.weight, self.rgb))


def run_method(make, fuse, device, repeats):
    """Best (integrate ms, extract ms) over repeats of ``fuse(make())``, with the last run's points
    and volume."""
    best = (float("inf"), float("inf"))
    for _ in range(repeats):
        sync(device)
        t0 = time.perf_counter()
        vol = make()
        fuse(vol)
        sync(device)
        t1 = time.perf_counter()
        xyz, rgb = vol.extract_points()
        sync(device)
        t2 = time.perf_counter()
        best = min(best, ((t1 - t0) * 1e3, (t2 - t1) * 1e3), key=sum)
    return best, xyz, vol


def sync(device):
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def mean_nn(a, b):
    from scipy.spatial import cKDTree
    return float(cKDTree(b).query(a)[0].mean())


def main(argv=None):
    p = argparse.ArgumentParser(prog="python -m bench.tsdf", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--devices", nargs="+", default=["cpu"] + (["cuda"] if torch.cuda.is_available() else []))
    p.add_argument("--frames", type=int, default=45)
    p.add_argument("--voxel", type=float, default=0.025)
    p.add_argument("--trunc", type=float, default=0.1)
    p.add_argument("--depth-trunc", type=float, default=3.0)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--repeats", type=int, default=1)
    args = p.parse_args(argv)

    scene = generate_scene(args.seed, with_points=False)
    poses = trajectory(scene, args.frames, seed=args.seed)
    K = np.asarray(SCANNET_K, np.float64)
    rendered = render_frames(scene, poses, K, SCANNET_SIZE)
    lo = np.asarray(scene["mesh"].vertices).min(0) - args.trunc
    hi = np.asarray(scene["mesh"].vertices).max(0) + args.trunc
    print(f"scene seed {args.seed}: room {np.round(hi - lo, 2).tolist()} m, {args.frames} frames "
          f"{SCANNET_SIZE[0]}x{SCANNET_SIZE[1]}, voxel {args.voxel} m, sdf_trunc {args.trunc} m, "
          f"depth_trunc {args.depth_trunc} m, torch threads {torch.get_num_threads()}")
    header = f"{'device':<8}{'method':<8}{'integrate ms':>14}{'ms/frame':>10}{'extract ms':>12}" \
             f"{'total ms':>10}{'points':>10}{'voxel MB':>10}{'to other (mm)':>15}"
    print(header)
    for name in args.devices:
        device = torch.device(name)
        frames = [(torch.from_numpy(d).to(device), torch.from_numpy(c).to(device), pose)
                  for d, c, pose in zip(rendered["depth"], rendered["color"], poses)]
        depths = torch.stack([d for d, _, _ in frames])
        colors = torch.stack([c for _, c, _ in frames])
        stacked_poses = np.stack(poses)

        def one_by_one(vol):
            for depth, color, pose in frames:
                vol.integrate(depth, color, K, pose, args.depth_trunc)

        def at_once(vol):
            vol.integrate_frames(depths, colors, K, stacked_poses, args.depth_trunc)

        make_sparse = lambda: TSDFVolume(args.voxel, args.trunc, device)  # noqa: E731
        make_dense = lambda: DenseTSDF(lo, hi, args.voxel, args.trunc, device)  # noqa: E731
        for fuse in (one_by_one, at_once):                      # warm-up: JIT
            run_method(make_sparse, fuse, device, 1)
        rows = {"sparse": run_method(make_sparse, one_by_one, device, args.repeats),
                "batched": run_method(make_sparse, at_once, device, args.repeats),
                "dense": run_method(make_dense, one_by_one, device, args.repeats)}
        points = {m: xyz.cpu().double().numpy() for m, (_, xyz, _) in rows.items()}
        n = len(frames)
        for method, ((ti, te), _, vol) in rows.items():
            mb = vol.nbytes / 2**20
            other = points["sparse" if method == "dense" else "dense"]
            print(f"{name:<8}{method:<8}{ti:>14.1f}{ti / n:>10.2f}{te:>12.1f}{ti + te:>10.1f}"
                  f"{len(points[method]):>10}{mb:>10.1f}{mean_nn(points[method], other) * 1e3:>15.2f}")
        dense_total = sum(rows["dense"][0])
        print(f"{name:<8}ratio   dense/sparse total time {dense_total / sum(rows['sparse'][0]):.2f}x, "
              f"dense/batched {dense_total / sum(rows['batched'][0]):.2f}x, "
              f"sparse blocks {rows['sparse'][2].num_blocks}")


if __name__ == "__main__":
    main()

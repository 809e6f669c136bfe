"""Run TUN3D on your own room: ``python -m tun3d.predict INPUT [--out DIR] [--checkpoint PATH]``.

INPUT is one of
  * a point cloud: ``.ply`` (vertices with optional colours), ``.bin`` (float32 N x 6, xyz rgb),
    ``.npy`` (N x 3 or N x 6) or ``.txt``/``.xyz`` (whitespace columns x y z [r g b]);
  * a folder of images: ScanNet-like ``<i>.jpg`` + ``<i>.png`` depth (mm) + ``<i>.txt`` cam2world
    (+ ``intrinsic.txt``) is fused by TSDF with no other model; images without depth or poses
    need ``--dust3r PATH`` (posed: poses given; unposed: DUSt3R + global alignment);
  * a video file (``.mp4``, ``.mov``, ...): 45 evenly spaced sharp frames, then as unposed images;
  * ``--demo`` instead of INPUT: a generated synthetic room (no download).

The model expects metres, z up and the floor at z = 0. The input is checked: coordinates that look
like millimetres or centimetres are rescaled, ``--align auto`` estimates gravity, wall directions and
the floor from the cloud, and every assumption is printed. Outputs in ``--out``: ``<name>.json``
(boxes and walls), ``<name>.txt`` (SpatialLM layout text), ``<name>.glb`` (points, box wireframes,
wall quads: opens in any glTF viewer), ``<name>.ply`` (the input cloud as used) and
``<name>_bev.png`` (bird's-eye view).
"""
from __future__ import annotations

import argparse
import os
import sys
import time

import numpy as np
import torch

POINT_EXTENSIONS = (".ply", ".bin", ".npy", ".txt", ".xyz")
VIDEO_EXTENSIONS = (".mp4", ".mov", ".avi", ".mkv", ".webm", ".m4v")


def read_point_cloud(path: str) -> np.ndarray:
    """A point-cloud file -> float32 [N,6] xyz rgb (rgb 0-255; grey 128 when the file has none)."""
    ext = os.path.splitext(path)[1].lower()
    if ext == ".ply":
        import trimesh
        geom = trimesh.load(path, process=False)
        xyz = np.asarray(geom.vertices, dtype=np.float32)
        colors = getattr(getattr(geom, "visual", None), "vertex_colors", None)
        if colors is None and hasattr(geom, "colors"):
            colors = geom.colors
        rgb = (np.asarray(colors, dtype=np.float32)[:, :3] if colors is not None and len(colors) == len(xyz)
               else np.full((len(xyz), 3), 128, np.float32))
        cloud = np.concatenate([xyz, rgb], 1)
    elif ext == ".bin":
        raw = np.fromfile(path, dtype=np.float32)
        if raw.size % 6:
            raise ValueError(f"{path}: a .bin cloud must hold float32 rows of 6 (x y z r g b); "
                             f"{raw.size} floats is not a multiple of 6")
        cloud = raw.reshape(-1, 6)
    elif ext == ".npy":
        cloud = np.load(path, allow_pickle=False).astype(np.float32)
    elif ext in (".txt", ".xyz"):
        cloud = np.loadtxt(path, dtype=np.float32, ndmin=2)
    else:
        raise ValueError(f"{path}: unknown point-cloud extension {ext!r}; use one of {POINT_EXTENSIONS}")
    if cloud.ndim != 2 or cloud.shape[1] not in (3, 6, 7):
        raise ValueError(f"{path}: expected N x 3 or N x 6 columns (x y z [r g b]), got shape {cloud.shape}")
    if cloud.shape[1] == 3:
        cloud = np.concatenate([cloud, np.full((len(cloud), 3), 128, np.float32)], 1)
    cloud = np.ascontiguousarray(cloud[:, :6])
    if len(cloud) == 0:
        raise ValueError(f"{path}: the point cloud is empty")
    finite = np.isfinite(cloud).all(1)
    if not finite.all():
        print(f"note: dropped {int((~finite).sum())} points with NaN/inf coordinates or colours")
        cloud = cloud[finite]
    return cloud


def check_units_and_floor(cloud: np.ndarray, align: str, scale: float | None) -> np.ndarray:
    """Bring a cloud to metres, z up, floor at z = 0; print what was assumed or changed."""
    cloud = cloud.copy()
    if cloud[:, 3:].max() <= 1.0:
        cloud[:, 3:] *= 255.0
        print("assumed: colours in 0-1, scaled to 0-255")
    if scale is not None:
        cloud[:, :3] *= scale
        print(f"applied: --scale {scale}")
    else:
        extent = float(np.percentile(cloud[:, :3], 99, axis=0).max() - np.percentile(cloud[:, :3], 1, axis=0).min())
        if extent > 400:
            cloud[:, :3] /= 1000.0
            print(f"assumed: millimetres (extent {extent:.0f}), converted to metres")
        elif extent > 60:
            cloud[:, :3] /= 100.0
            print(f"assumed: centimetres (extent {extent:.0f}), converted to metres")
    if align == "auto":
        from tun3d.recon.pipelines import auto_align
        T, info = auto_align(cloud[:, :3], scale=1.0)
        cloud[:, :3] = cloud[:, :3] @ T[:3, :3].T + T[:3, 3]
        print(f"applied: --align auto (up {np.round(info['up'], 3).tolist()}, yaw {np.degrees(info['yaw']):.1f} deg, "
              f"floor at z = 0)")
    else:
        floor = float(np.percentile(cloud[:, 2], 0.5))
        if abs(floor) > 0.05:
            cloud[:, 2] -= floor
            print(f"assumed: z is up; moved the floor (0.5 % z quantile {floor:.2f} m) to z = 0")
    return cloud


def reconstruct_folder(folder: str, dust3r: str | None, n_frames: int) -> np.ndarray:
    """An image folder -> cloud [N,6]: RGB-D + poses by TSDF fusion; images only by DUSt3R."""
    import glob
    from tun3d.recon.rgbd import fuse_rgbd, read_posed_images
    has = lambda ext: bool(glob.glob(os.path.join(folder, f"*{ext}")))
    if has(".png") and has(".txt") and has(".jpg"):
        frames = read_posed_images(folder, n=n_frames)
        print(f"assumed: ScanNet-like posed RGB-D frames (depth png in mm), {len(frames)} used; TSDF fusion")
        return fuse_rgbd(frames)
    images = sorted(glob.glob(os.path.join(folder, "*.jpg")) + glob.glob(os.path.join(folder, "*.png")))
    if not images:
        raise ValueError(f"{folder}: no .jpg/.png images found")
    return _dust3r_points(images, dust3r, n_frames)


def _dust3r_points(images, dust3r: str | None, n_frames: int) -> np.ndarray:
    if dust3r is None:
        raise ValueError("images without depth need DUSt3R: pass --dust3r PATH to "
                         "DUSt3R_ViTLarge_BaseDecoder_512_dpt.pth (from naver on Hugging Face)")
    from tun3d.recon.pipelines import unposed_points
    print(f"assumed: unposed images ({len(images)} given, at most {n_frames} used); DUSt3R + global "
          "alignment; gravity, walls and floor estimated, scale from a 1.5 m camera height")
    return unposed_points(images, dust3r, alignment="auto", num_frames=n_frames)


def reconstruct_video(path: str, dust3r: str | None, n_frames: int) -> np.ndarray:
    from tun3d.recon.rgbd import sample_video
    _, frames = sample_video(path, n=n_frames)
    return _dust3r_points(frames, dust3r, n_frames)


def load_input(args) -> tuple[str, np.ndarray]:
    """(scene name, float32 [N,6] cloud in metres, z up) from whatever INPUT is."""
    if args.demo:
        from tun3d.data.synthetic import generate_scene
        scene = generate_scene(args.seed)
        print(f"demo: generated synthetic room {scene['name']} ({len(scene['points'])} points, "
              f"{len(scene['boxes'])} objects, {len(scene['walls'])} walls)")
        return scene["name"], scene["points"]
    path = args.input
    if path is None:
        raise ValueError("give an INPUT (point cloud, image folder or video) or --demo")
    if not os.path.exists(path):
        raise FileNotFoundError(f"input {path!r} does not exist")
    name = os.path.splitext(os.path.basename(os.path.normpath(path)))[0]
    ext = os.path.splitext(path)[1].lower()
    if os.path.isdir(path):
        print(f"reconstructing {path} ...")
        return name, reconstruct_folder(path, dust3r=args.dust3r, n_frames=args.frames)
    if ext in VIDEO_EXTENSIONS:
        print(f"reconstructing video {path} ...")
        return name, reconstruct_video(path, dust3r=args.dust3r, n_frames=args.frames)
    return name, read_point_cloud(path)


def write_outputs(out_dir, name, cloud, pred, class_names) -> list:
    from tun3d.io.export import to_json, write_ply, write_scene_glb
    from tun3d.io.plots import bev_png
    from tun3d.io.spatiallm import format_layout
    os.makedirs(out_dir, exist_ok=True)
    base = os.path.join(out_dir, name)
    to_json(pred, class_names, base + ".json")
    with open(base + ".txt", "w") as f:
        f.write(format_layout(pred["walls"], pred["boxes"], pred["labels"], class_names))
    write_scene_glb(base + ".glb", cloud, pred["boxes"], pred["labels"], pred["walls"], class_names)
    write_ply(base + ".ply", cloud)
    bev_png(base + "_bev.png", cloud, pred["boxes"], pred["labels"], pred["walls"], class_names)
    return [base + ext for ext in (".json", ".txt", ".glb", ".ply", "_bev.png")]


def parse_args(argv=None):
    p = argparse.ArgumentParser(prog="python -m tun3d.predict", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("input", nargs="?", help="point cloud file, image folder or video")
    p.add_argument("--demo", action="store_true", help="run on a generated synthetic room")
    p.add_argument("--seed", type=int, default=7, help="--demo: which synthetic room")
    p.add_argument("--checkpoint", default=None, help="model file (default: the shipped demo model)")
    p.add_argument("--out", default="out", help="output folder (default ./out)")
    p.add_argument("--align", choices=("none", "auto"), default="none",
                   help="auto: estimate gravity, wall directions and floor from the cloud")
    p.add_argument("--scale", type=float, default=None, help="multiply coordinates by this (to metres)")
    p.add_argument("--dust3r", default=None, help="DUSt3R checkpoint for images without depth")
    p.add_argument("--frames", type=int, default=45, help="frames used from an image folder or video")
    p.add_argument("--device", default=None, help="cuda or cpu (default: cuda when available)")
    return p.parse_args(argv)


def main(argv=None):
    args = parse_args(argv)
    from eval.run import load_model
    device = torch.device(args.device or ("cuda" if torch.cuda.is_available() else "cpu"))
    try:
        name, cloud = load_input(args)
        cloud = check_units_and_floor(cloud, args.align, args.scale)
    except (FileNotFoundError, ValueError) as err:
        sys.exit(f"error: {err}")
    model = load_model(args.checkpoint, device)
    start = time.perf_counter()
    pred = model.predict(cloud)
    pred = {k: v.detach().cpu().numpy() if isinstance(v, torch.Tensor) else v for k, v in pred.items()}
    seconds = time.perf_counter() - start
    class_names = pred["class_names"]
    files = write_outputs(args.out, name, cloud, pred, class_names)
    print(f"{name}: {len(pred['boxes'])} objects, {len(pred['walls'])} walls in {seconds * 1e3:.0f} ms on {device}")
    for label in np.unique(pred["labels"]).tolist():
        print(f"  {class_names[label]}: {int((pred['labels'] == label).sum())}")
    print("wrote " + ", ".join(files))


if __name__ == "__main__":
    main()

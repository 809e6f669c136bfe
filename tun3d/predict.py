"""Run TUN3D on your own room: ``python -m tun3d.predict INPUT [--out DIR] [--checkpoint PATH]``.

INPUT is one of
  * a point cloud: ``.ply`` (vertices with optional colours), ``.bin`` (float32 N x 6, xyz rgb),
    ``.npy`` (N x 3 or N x 6) or ``.txt``/``.xyz`` (whitespace columns x y z [r g b]);
  * a folder of images: ScanNet-like ``<i>.jpg`` + ``<i>.png`` depth (uint16 mm) + ``<i>.txt``
    cam2world + ``intrinsic.txt`` is fused by TSDF with no other model; images without depth
    need ``--dust3r PATH`` (unposed: DUSt3R + global alignment, gravity and floor estimated);
  * a video file (``.mp4``, ``.mov``, ...): ``--frames`` evenly spaced sharp frames, then as
    unposed images (needs ``--dust3r PATH``);
  * ``--demo`` instead of INPUT: a generated synthetic room (no download).

The model expects metres, z up and the floor at z = 0. The input is checked and every assumption
is printed: colours in 0-1 (or 16-bit) are brought to 0-255; a cloud whose largest extent is over
50 units is taken as centimetres, over 2000 units as millimetres (``--scale`` overrides); the
floor (0.5 % height quantile) is moved to z = 0; ``--align auto`` estimates gravity, wall
directions and the floor from the cloud instead. Outputs in ``--out``: ``<name>.json``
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
DEMO_CHECKPOINT = os.path.join(os.path.dirname(__file__), "weights", "synthetic_demo.safetensors")
DEMO_SEED = 1_000_007  # a held-out room: the demo model trained on seeds 0-799
CM_EXTENT, MM_EXTENT = 50.0, 2000.0  # largest extent (units) above which a cloud is read as cm / mm


def load_model(checkpoint: str | None, device) -> "torch.nn.Module":
    """TUN3D from ``checkpoint`` (default: the shipped demo model) on ``device``; exits with a
    message (no traceback) when the file is missing or is not a TUN3D checkpoint."""
    from tun3d.model import TUN3D
    path = checkpoint or DEMO_CHECKPOINT
    if not os.path.isfile(path):
        sys.exit(f"error: checkpoint {path!r} not found" + (
            "" if checkpoint else " (the demo model ships with the package; pass --checkpoint PATH "
                                  "or train one with `python -m training.run synthetic`)"))
    try:
        return TUN3D.from_checkpoint(path).to(device)
    except Exception as err:  # safetensors raises its own error type for files of another format
        sys.exit(f"error: cannot load checkpoint {path!r}: {err}")


def resolve_device(name: str | None) -> torch.device:
    """--device value -> torch.device (default cuda when available); exits on an unusable one."""
    try:
        device = torch.device(name or ("cuda" if torch.cuda.is_available() else "cpu"))
    except RuntimeError as err:
        sys.exit(f"error: --device {name!r}: {err}")
    if device.type == "cuda" and not torch.cuda.is_available():
        sys.exit("error: --device cuda, but torch sees no CUDA device (use --device cpu)")
    if device.type not in ("cuda", "cpu"):
        sys.exit(f"error: --device must be cuda or cpu, got {name!r}")
    return device


def read_point_cloud(path: str) -> np.ndarray:
    """A point-cloud file -> float32 [N,6] xyz rgb (rgb 0-255; grey 128 when the file has none)."""
    ext = os.path.splitext(path)[1].lower()
    if ext == ".ply":
        import trimesh
        try:
            geom = trimesh.load(path, process=False)
        except Exception as err:  # trimesh raises many types on malformed files
            raise ValueError(f"{path}: not a readable PLY file ({err})") from None
        if not hasattr(geom, "vertices"):  # an empty PLY loads as an empty trimesh.Scene
            raise ValueError(f"{path}: the point cloud is empty (no vertices)")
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
        if os.path.getsize(path) == 0:
            raise ValueError(f"{path}: the point cloud is empty")
        try:
            cloud = np.loadtxt(path, dtype=np.float32, ndmin=2)
        except ValueError as err:
            raise ValueError(f"{path}: not whitespace-separated numbers x y z [r g b] ({err})") from None
    else:
        raise ValueError(f"{path}: unknown point-cloud extension {ext!r}; use one of "
                         f"{', '.join(POINT_EXTENSIONS)} (or give an image folder or a video)")
    if cloud.ndim != 2 or cloud.shape[1] not in (3, 6, 7):
        raise ValueError(f"{path}: expected N x 3 or N x 6 columns (x y z [r g b]), got shape {cloud.shape}")
    if cloud.shape[1] == 3:
        cloud = np.concatenate([cloud, np.full((len(cloud), 3), 128, np.float32)], 1)
    cloud = np.ascontiguousarray(cloud[:, :6])
    finite = np.isfinite(cloud).all(1)
    if not finite.all():
        print(f"note: dropped {int((~finite).sum())} points with NaN/inf coordinates or colours")
        cloud = cloud[finite]
    if len(cloud) == 0:
        raise ValueError(f"{path}: the point cloud is empty")
    return cloud


def check_units_and_floor(cloud: np.ndarray, align: str, scale: float | None) -> np.ndarray:
    """Bring a cloud [N,6] (xyz, rgb) to metres, z up, floor at z = 0 and rgb 0-255 -> a new
    float32 [N,6]; print what was assumed or changed.

    Colours: all <= 1 are taken as 0-1 (x 255), any > 255 as 16-bit (x 255/65535). Units, unless
    ``scale`` multiplies the coordinates: the largest per-axis extent (1-99 % quantiles) over
    ``CM_EXTENT`` (50) is read as centimetres, over ``MM_EXTENT`` (2000) as millimetres (a room of
    0.5-20 m in cm, of 2 m or more in mm). Floor: ``align="auto"`` runs ``auto_align`` (gravity,
    wall directions, floor); ``"none"`` keeps z up and moves the 0.5 % z quantile to 0 when it is
    more than 5 cm away.
    """
    cloud = np.array(cloud, dtype=np.float32)
    if cloud.ndim != 2 or cloud.shape[1] != 6 or len(cloud) == 0:
        raise ValueError(f"cloud must be a non-empty [N,6] array (xyz rgb), got shape {cloud.shape}")
    top = float(cloud[:, 3:].max())
    if top <= 1.0:
        cloud[:, 3:] *= 255.0
        print("assumed: colours in 0-1, scaled to 0-255")
    elif top > 255.0:
        cloud[:, 3:] *= 255.0 / 65535.0
        print(f"assumed: 16-bit colours (max {top:.0f}), scaled to 0-255")
    if scale is not None:
        if not (np.isfinite(scale) and scale > 0):
            raise ValueError(f"--scale must be a positive number, got {scale}")
        cloud[:, :3] *= scale
        print(f"applied: --scale {scale}")
    else:
        extent = float((np.percentile(cloud[:, :3], 99, axis=0) - np.percentile(cloud[:, :3], 1, axis=0)).max())
        if extent > MM_EXTENT:
            cloud[:, :3] /= 1000.0
            print(f"assumed: millimetres (largest extent {extent:.0f}), converted to metres; "
                  "pass --scale to override")
        elif extent > CM_EXTENT:
            cloud[:, :3] /= 100.0
            print(f"assumed: centimetres (largest extent {extent:.0f}), converted to metres; "
                  "pass --scale to override")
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
        height = float(np.percentile(cloud[:, 2], 99.5) - np.percentile(cloud[:, 2], 0.5))
        if height > 5.0:
            print(f"warning: the cloud is {height:.1f} m tall; if z is not up, pass --align auto")
    return cloud


def reconstruct_folder(folder: str, dust3r: str | None, n_frames: int, device="cpu") -> np.ndarray:
    """An image folder -> cloud [N,6]: RGB-D + poses by TSDF fusion; images only by DUSt3R."""
    import glob
    from tun3d.recon.rgbd import fuse_rgbd, read_posed_images
    has = lambda ext: bool(glob.glob(os.path.join(folder, f"*{ext}")))  # noqa: E731
    if has(".png") and has(".txt") and has(".jpg"):
        frames = read_posed_images(folder, n=n_frames)
        print(f"assumed: ScanNet-like posed RGB-D frames (depth png in mm), {len(frames)} used; TSDF fusion")
        return fuse_rgbd(frames, device=device)
    images = sorted(glob.glob(os.path.join(folder, "*.jpg")) + glob.glob(os.path.join(folder, "*.png")))
    if not images:
        raise ValueError(f"{folder}: no .jpg/.png images found (and no posed RGB-D frames: "
                         "<i>.jpg + <i>.png depth + <i>.txt pose + intrinsic.txt)")
    _need_dust3r(dust3r, f"{folder} holds images without depth and poses")
    return _dust3r_points(images, dust3r, n_frames, device)


def _need_dust3r(dust3r: str | None, what: str) -> None:
    if dust3r is None:
        raise ValueError(f"{what}: images without depth need DUSt3R: pass --dust3r PATH to "
                         "DUSt3R_ViTLarge_BaseDecoder_512_dpt (naver on Hugging Face)")


def _dust3r_points(images, dust3r: str, n_frames: int, device) -> np.ndarray:
    from tun3d.recon.pipelines import unposed_points
    print(f"assumed: unposed images ({len(images)} given, at most {n_frames} used); DUSt3R + global "
          "alignment; gravity, walls and floor estimated, scale from a 1.5 m camera height")
    return unposed_points(images, dust3r, alignment="auto", num_frames=n_frames, device=device)


def reconstruct_video(path: str, dust3r: str | None, n_frames: int, device="cpu") -> np.ndarray:
    """A video file -> cloud [N,6]: ``n_frames`` sharp frames, then DUSt3R as unposed images."""
    from tun3d.recon.rgbd import sample_video
    _need_dust3r(dust3r, f"{path} is a video")
    _, frames = sample_video(path, n=n_frames)
    return _dust3r_points(frames, dust3r, n_frames, device)


def load_input(args, device="cpu") -> tuple[str, np.ndarray, dict | None]:
    """(scene name, float32 [N,6] cloud as read, ground truth) from whatever INPUT is; the ground
    truth (dict with boxes, labels, walls, in the cloud's frame) is known only for ``--demo``."""
    if args.demo and args.input is not None:
        raise ValueError("give either an INPUT or --demo, not both")
    if args.frames < 1:
        raise ValueError(f"--frames must be >= 1, got {args.frames}")
    if args.demo:
        from tun3d.data.synthetic import generate_scene
        scene = generate_scene(args.seed)
        print(f"demo: generated synthetic room {scene['name']} ({len(scene['points'])} points, "
              f"{len(scene['boxes'])} objects, {len(scene['walls'])} walls)")
        return scene["name"], scene["points"], {k: scene[k] for k in ("boxes", "labels", "walls")}
    path = args.input
    if path is None:
        raise ValueError("give an INPUT (point cloud, image folder or video) or --demo")
    if not os.path.exists(path):
        raise FileNotFoundError(f"input {path!r} does not exist")
    name = os.path.splitext(os.path.basename(os.path.normpath(path)))[0]
    ext = os.path.splitext(path)[1].lower()
    if os.path.isdir(path):
        print(f"reconstructing {path} ...")
        return name, reconstruct_folder(path, dust3r=args.dust3r, n_frames=args.frames, device=device), None
    if ext in VIDEO_EXTENSIONS:
        print(f"reconstructing video {path} ...")
        return name, reconstruct_video(path, dust3r=args.dust3r, n_frames=args.frames, device=device), None
    return name, read_point_cloud(path), None


OUTPUT_SUFFIXES = (".json", ".txt", ".glb", ".ply", "_bev.png")


def output_paths(out_dir: str, name: str) -> list:
    """The files ``write_outputs`` writes for scene ``name``, in ``OUTPUT_SUFFIXES`` order."""
    return [os.path.join(out_dir, name + suffix) for suffix in OUTPUT_SUFFIXES]


def write_outputs(out_dir, name, cloud, pred, class_names, gt=None) -> list:
    """Write every output of ``OUTPUT_SUFFIXES``; the BEV draws ``gt`` (boxes, labels, walls)
    underneath the prediction when given. Returns the paths."""
    from tun3d.io.export import to_json, write_ply, write_scene_glb
    from tun3d.io.plots import bev_png
    from tun3d.io.spatiallm import format_layout
    os.makedirs(out_dir, exist_ok=True)
    json_path, txt_path, glb_path, ply_path, bev_path = paths = output_paths(out_dir, name)
    to_json(pred, class_names, json_path)
    with open(txt_path, "w") as f:
        f.write(format_layout(pred["walls"], pred["boxes"], pred["labels"], class_names))
    write_scene_glb(glb_path, cloud, pred["boxes"], pred["labels"], pred["walls"], class_names)
    write_ply(ply_path, cloud)
    bev_png(bev_path, cloud, pred["boxes"], pred["labels"], pred["walls"], class_names, gt=gt)
    return paths


def parse_args(argv=None):
    p = argparse.ArgumentParser(prog="python -m tun3d.predict", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("input", nargs="?", help="point cloud file, image folder or video")
    p.add_argument("--demo", action="store_true", help="run on a generated synthetic room")
    p.add_argument("--seed", type=int, default=DEMO_SEED,
                   help="--demo: which synthetic room (default: one the demo model did not train on)")
    p.add_argument("--checkpoint", default=None, help="model file (default: the shipped demo model)")
    p.add_argument("--out", default="out", help="output folder (default ./out)")
    p.add_argument("--align", choices=("none", "auto"), default="none",
                   help="auto: estimate gravity, wall directions and floor from the cloud")
    p.add_argument("--scale", type=float, default=None, help="multiply coordinates by this (to metres)")
    p.add_argument("--dust3r", default=None, help="DUSt3R checkpoint for images without depth")
    p.add_argument("--frames", type=int, default=45, help="frames used from an image folder or video")
    p.add_argument("--device", default=None, help="cuda or cpu (default: cuda when available)")
    p.add_argument("--min-score", type=float, default=0.3,
                   help="boxes below this score are left out of the outputs (default 0.3; the model "
                        "keeps boxes down to 0.01 for mAP evaluation)")
    return p.parse_args(argv)


def main(argv=None):
    args = parse_args(argv)
    if not 0.0 <= args.min_score <= 1.0:
        sys.exit(f"error: --min-score must be a score between 0 and 1, got {args.min_score}")
    device = resolve_device(args.device)
    if device.type == "cpu":
        # freed memory kept for the next tensors rather than faulted in again (an image input's
        # reconstruction too): the demo's CPU predict took 207-276 ms instead of 276-356 (three
        # runs each way, 2-core box)
        from kernels.runtime import retain_freed_memory
        retain_freed_memory()
    if args.input is not None and os.path.isfile(args.input):
        clash = [p for p in output_paths(args.out, os.path.splitext(os.path.basename(args.input))[0])
                 if os.path.exists(p) and os.path.samefile(p, args.input)]
        if clash:
            sys.exit(f"error: writing the outputs to {args.out!r} would overwrite the input {args.input!r}; "
                     "choose another --out")
    try:
        name, cloud, gt = load_input(args, device)
        # the demo room is generated in the project frame: aligning it could only move it off its GT
        cloud = check_units_and_floor(cloud, "none" if args.demo else args.align, args.scale)
    except (FileNotFoundError, ValueError) as err:
        sys.exit(f"error: {err}")
    model = load_model(args.checkpoint, device)
    start = time.perf_counter()
    pred = model.predict(cloud)
    pred = {k: v.detach().cpu().numpy() if isinstance(v, torch.Tensor) else v for k, v in pred.items()}
    seconds = time.perf_counter() - start
    class_names = pred["class_names"]
    confident = pred["scores"] >= args.min_score
    for key in ("boxes", "scores", "labels"):
        pred[key] = pred[key][confident]
    files = write_outputs(args.out, name, cloud, pred, class_names, gt)
    print(f"{name}: {len(pred['boxes'])} objects, {len(pred['walls'])} walls in {seconds * 1e3:.0f} ms on {device}")
    for label in np.unique(pred["labels"]).tolist():
        print(f"  {class_names[label]}: {int((pred['labels'] == label).sum())}")
    print("wrote " + ", ".join(files))


if __name__ == "__main__":
    main()

"""Posed RGB-D frames -> coloured point cloud by TSDF fusion, and frame selection for the CLIs.

- ``read_posed_images(folder)``: a ScanNet-like ``posed_images/<scene>/`` folder (``<i>.jpg`` colour,
  ``<i>.png`` uint16 depth in mm, ``<i>.txt`` cam2world 4x4, ``intrinsic.txt`` 4x4) -> frames;
  ``frames_from_arrays(...)`` does the same for arrays in memory.
- ``fuse_rgbd(frames, ...)``: TSDF fusion with ``kernels.TSDFVolume`` (TUN3D's settings: voxel
  2.5 cm, sdf_trunc 0.1 m, depth_trunc 3 m, as its Open3D ScalableTSDFVolume) -> points [N,6].
- ``select_frames(n_total, n)``: TUN3D's evenly spaced frame subset.
- ``sample_video(path, n)``: evenly spaced, sharp frames of a video (OpenCV).
"""
from __future__ import annotations

import os
import re
from dataclasses import dataclass
from typing import Iterable, Sequence

import cv2
import numpy as np
import torch

__all__ = ["RGBDFrame", "read_posed_images", "frames_from_arrays", "fuse_rgbd", "select_frames",
           "sample_video", "sharpness"]


@dataclass
class RGBDFrame:
    """One posed RGB-D frame.

    depth float32 [H,W] metres (0 = invalid); color uint8 [H,W,3] RGB registered to the depth;
    K float64 [3,3] intrinsics of the depth image; cam2world float64 [4,4]; name: its file stem.
    """
    depth: np.ndarray
    color: np.ndarray
    K: np.ndarray
    cam2world: np.ndarray
    name: str = ""


def select_frames(n_total: int, n: int = 45) -> np.ndarray:
    """TUN3D's subset: ``np.linspace(0, n_total - 1, n).astype(int)``.

    int64 [n]; indices repeat when n > n_total (as in TUN3D's code)."""
    if int(n_total) < 1 or int(n) < 1:
        raise ValueError(f"need n_total >= 1 and n >= 1, got n_total={n_total}, n={n}")
    return np.linspace(0, int(n_total) - 1, int(n)).astype(np.int64)


def _read_matrix(path: str) -> np.ndarray:
    try:
        m = np.loadtxt(path, dtype=np.float64)
    except ValueError as err:
        raise ValueError(f"{path}: not a whitespace-separated matrix ({err})") from None
    return m


def _intrinsics(path: str) -> np.ndarray:
    m = _read_matrix(path)
    if m.shape not in ((3, 3), (4, 4)):
        raise ValueError(f"{path}: intrinsics must be 3x3 or 4x4, got shape {m.shape}")
    return m[:3, :3].copy()


def _scale_intrinsics(K: np.ndarray, sx: float, sy: float) -> np.ndarray:
    """K of an image resized by (sx, sy), pixel centres at integer coordinates."""
    K = K.copy()
    K[0, 0] *= sx
    K[1, 1] *= sy
    K[0, 2] = (K[0, 2] + 0.5) * sx - 0.5
    K[1, 2] = (K[1, 2] + 0.5) * sy - 0.5
    return K


def read_posed_images(folder: str, n: int | None = None, depth_scale: float = 1000.0) -> list[RGBDFrame]:
    """Frames of a ScanNet-like posed_images folder, in numeric order of their file names.

    Frames whose pose is not finite are dropped (as ScanNet's -inf poses), then ``n`` of the rest
    are kept with ``select_frames`` (all when None). Depth is ``png / depth_scale`` metres.
    ``intrinsic.txt`` is the colour camera's; when the colour image is larger than the depth image
    it is resized to the depth's size and K scaled with it. A folder's ``intrinsic_depth.txt``,
    when present, is used as the depth image's K instead.
    """
    if not os.path.isdir(folder):
        raise FileNotFoundError(f"no posed_images folder at {folder}")
    k_path = os.path.join(folder, "intrinsic.txt")
    if not os.path.isfile(k_path):
        raise FileNotFoundError(f"{folder} has no intrinsic.txt")
    K_color = _intrinsics(k_path)
    depth_k_path = os.path.join(folder, "intrinsic_depth.txt")
    K_depth = _intrinsics(depth_k_path) if os.path.isfile(depth_k_path) else None
    stems = sorted({m.group(1) for m in (re.fullmatch(r"(\d+)\.jpg", f) for f in os.listdir(folder)) if m},
                   key=int)
    stems = [s for s in stems if os.path.isfile(os.path.join(folder, s + ".png"))
             and os.path.isfile(os.path.join(folder, s + ".txt"))]
    if not stems:
        raise FileNotFoundError(f"{folder} has no <i>.jpg + <i>.png + <i>.txt frames")
    poses = {}
    for s in stems:
        pose = _read_matrix(os.path.join(folder, s + ".txt"))
        if pose.shape != (4, 4):
            raise ValueError(f"{folder}/{s}.txt: pose must be 4x4, got shape {pose.shape}")
        if np.isfinite(pose).all():
            poses[s] = pose
    stems = [s for s in stems if s in poses]
    if not stems:
        raise ValueError(f"{folder}: no frame has a finite pose")
    if n is not None:
        stems = [stems[i] for i in select_frames(len(stems), n)]

    frames = []
    for s in stems:
        depth_raw = cv2.imread(os.path.join(folder, s + ".png"), cv2.IMREAD_UNCHANGED)
        bgr = cv2.imread(os.path.join(folder, s + ".jpg"), cv2.IMREAD_COLOR)
        if depth_raw is None or bgr is None:
            raise ValueError(f"{folder}/{s}: cannot read the depth png or the colour jpg")
        if depth_raw.ndim != 2 or depth_raw.dtype != np.uint16:
            raise ValueError(f"{folder}/{s}.png: depth must be single-channel uint16, got "
                             f"{depth_raw.dtype} {depth_raw.shape}")
        h, w = depth_raw.shape
        color = bgr[:, :, ::-1]
        K = K_depth
        if color.shape[:2] != (h, w):
            ch, cw = color.shape[:2]
            if K is None:
                K = _scale_intrinsics(K_color, w / cw, h / ch)
            color = cv2.resize(color, (w, h), interpolation=cv2.INTER_AREA)
        elif K is None:
            K = K_color
        frames.append(RGBDFrame(depth=(depth_raw.astype(np.float32) / depth_scale),
                                color=np.ascontiguousarray(color), K=K.copy(), cam2world=poses[s], name=s))
    return frames


def frames_from_arrays(depths, colors, K, cam2world, names: Sequence[str] | None = None) -> list[RGBDFrame]:
    """Frames from arrays: depths float [T,H,W] metres, colors uint8 [T,H,W,3] RGB, K [3,3] (one for
    all) or [T,3,3], cam2world [T,4,4]. Frames with a non-finite pose are dropped."""
    depths = np.asarray(depths, np.float32)
    colors = np.asarray(colors)
    K = np.asarray(K, np.float64)
    poses = np.asarray(cam2world, np.float64)
    if depths.ndim != 3:
        raise ValueError(f"depths must be [T,H,W], got shape {depths.shape}")
    t = depths.shape[0]
    if colors.shape != depths.shape + (3,) or colors.dtype != np.uint8:
        raise ValueError(f"colors must be uint8 [T,H,W,3] = {depths.shape + (3,)}, "
                         f"got {colors.dtype} {colors.shape}")
    if K.shape == (3, 3):
        K = np.broadcast_to(K, (t, 3, 3))
    if K.shape != (t, 3, 3):
        raise ValueError(f"K must be [3,3] or [T,3,3] with T={t}, got shape {K.shape}")
    if poses.shape != (t, 4, 4):
        raise ValueError(f"cam2world must be [T,4,4] with T={t}, got shape {poses.shape}")
    names = [str(i) for i in range(t)] if names is None else list(names)
    return [RGBDFrame(depths[i], colors[i], K[i].copy(), poses[i], names[i])
            for i in range(t) if np.isfinite(poses[i]).all()]


def fuse_rgbd(frames: Iterable[RGBDFrame], voxel_size: float = 0.025, sdf_trunc: float = 0.1,
              depth_trunc: float = 3.0, device: torch.device | str = "cpu",
              axis_align: np.ndarray | None = None, weight_threshold: float = 1.0) -> np.ndarray:
    """TSDF-fuse posed RGB-D frames -> float32 [N,6] points (xyz metres, rgb 0-255).

    ``axis_align`` (4x4, e.g. ScanNet's axis_align_matrix) is applied to the fused points.
    ``weight_threshold``: a surface point needs that many observations at both voxels of its edge
    (1: any, as Open3D's legacy ``extract_point_cloud``).
    """
    from kernels import TSDFVolume
    from kernels.tsdf import FRAMES_PER_BATCH

    volume = TSDFVolume(voxel_size, sdf_trunc, device)
    batch, n = [], 0

    def flush():
        if batch:
            volume.integrate_frames(
                torch.from_numpy(np.stack([f.depth for f in batch]).astype(np.float32)).to(volume.device),
                torch.from_numpy(np.stack([f.color for f in batch])).to(volume.device),
                np.stack([f.K for f in batch]), np.stack([f.cam2world for f in batch]), depth_trunc)
            batch.clear()

    for frame in frames:  # fused a batch at a time (frames of one size), as one by one
        if batch and (len(batch) == FRAMES_PER_BATCH or frame.depth.shape != batch[0].depth.shape):
            flush()
        batch.append(frame)
        n += 1
    flush()
    if n == 0:
        raise ValueError("fuse_rgbd needs at least one frame")
    xyz, rgb = volume.extract_points(weight_threshold)
    xyz = xyz.cpu().double().numpy()
    if axis_align is not None:
        A = np.asarray(axis_align, np.float64)
        if A.shape != (4, 4) or not np.isfinite(A).all():
            raise ValueError(f"axis_align must be a finite 4x4 matrix, got shape {A.shape}")
        xyz = xyz @ A[:3, :3].T + A[:3, 3]
    return np.concatenate([xyz, rgb.cpu().numpy()], 1).astype(np.float32)


def sharpness(rgb: np.ndarray) -> float:
    """Variance of the Laplacian of the grey image (higher = sharper), for uint8 [H,W,3] RGB."""
    grey = cv2.cvtColor(np.ascontiguousarray(rgb), cv2.COLOR_RGB2GRAY)
    return float(cv2.Laplacian(grey, cv2.CV_64F).var())


def _video_frames(path: str):
    """Yield the RGB uint8 frames of a video file in order."""
    cap = cv2.VideoCapture(path)
    if not cap.isOpened():
        raise ValueError(f"OpenCV cannot open the video {path}")
    try:
        while True:
            ok, bgr = cap.read()
            if not ok:
                return
            yield bgr[:, :, ::-1]
    finally:
        cap.release()


def sample_video(path: str, n: int = 45, blur_threshold: float | None = 100.0):
    """``n`` evenly spaced frames of a video, each blurred one replaced by the sharpest nearby frame.

    Frame ``t`` is blurred when ``sharpness(t) < blur_threshold`` (None: keep every target). Its
    replacement is the sharpest frame within half the spacing on either side (ties: the nearest),
    so the chosen frames keep their order. Reads the video twice (sharpness, then frames), keeping
    only the chosen frames in memory.

    Returns:
        indices int64 [M] (M = min(n, number of frames), ascending) and a list of M RGB uint8
        [H,W,3] images.
    """
    if not os.path.isfile(path):
        raise FileNotFoundError(f"no video file at {path}")
    if int(n) < 1:
        raise ValueError(f"n must be >= 1, got {n}")
    scores = np.array([sharpness(f) for f in _video_frames(path)])
    total = len(scores)
    if total == 0:
        raise ValueError(f"{path}: no frames could be decoded")
    targets = np.unique(select_frames(total, min(int(n), total)))
    chosen = targets.copy()
    if blur_threshold is not None:
        bounds = np.concatenate([[0], (targets[:-1] + targets[1:] + 1) // 2, [total]])
        for i, t in enumerate(targets):
            if scores[t] >= blur_threshold:
                continue
            lo, hi = bounds[i], bounds[i + 1]
            window = np.arange(lo, hi)
            best = scores[lo:hi].max()
            candidates = window[scores[lo:hi] == best]
            chosen[i] = candidates[np.argmin(np.abs(candidates - t))]
    wanted = set(chosen.tolist())
    images = {}
    for i, frame in enumerate(_video_frames(path)):
        if i in wanted:
            images[i] = np.ascontiguousarray(frame)
        if len(images) == len(wanted):
            break
    if len(images) != len(wanted):
        raise ValueError(f"{path}: the video changed between its two reads")
    return chosen, [images[i] for i in chosen.tolist()]

"""Images for DUSt3R: loading, resizing/cropping as DUSt3R does, normalisation, pair graphs.

Preprocessing (DUSt3R's ``load_images(size=512)``): resize so the long side is ``size`` (each side
``round(side * size / long_side)``), then centre-crop both sides to multiples of 16 (a square image is
cropped to 4:3 unless ``square_ok``). ``size=224`` instead resizes the short side to 224 and centre-crops
a 224 square. Pixels are normalised as ``(rgb / 255 - 0.5) / 0.5`` (DUSt3R's mean = std = 0.5).
Resampling uses OpenCV (INTER_AREA when shrinking, INTER_CUBIC when enlarging), where DUSt3R uses
PIL's LANCZOS / BICUBIC: values differ slightly, the geometry is identical.

Geometry of the transform (pixel centres at integer coordinates, OpenCV convention):
``u_net = (u + 0.5) * sx - 0.5 - x0`` and likewise for v; ``adjust_intrinsics`` applies it to K.
"""
from __future__ import annotations

import os
from dataclasses import dataclass

import cv2
import numpy as np
import torch

__all__ = ["Preprocess", "preprocess_image", "load_images", "adjust_intrinsics",
           "resize_depth", "make_pairs", "normalize"]


@dataclass(frozen=True)
class Preprocess:
    """How one image was mapped to the network grid: original (h, w), resized (h, w), crop origin."""
    orig_hw: tuple[int, int]
    resized_hw: tuple[int, int]
    crop_xy: tuple[int, int]
    out_hw: tuple[int, int]

    @property
    def scale_xy(self) -> tuple[float, float]:
        return (self.resized_hw[1] / self.orig_hw[1], self.resized_hw[0] / self.orig_hw[0])


def _plan(h: int, w: int, size: int, square_ok: bool) -> Preprocess:
    if size == 224:
        s = 224 / min(h, w)
    else:
        s = size / max(h, w)
    rw, rh = int(round(w * s)), int(round(h * s))
    cx, cy = rw // 2, rh // 2
    if size == 224:
        half = min(cx, cy)
        hw_, hh = half, half
    else:
        hw_, hh = ((2 * cx) // 16) * 8, ((2 * cy) // 16) * 8
        if not square_ok and rw == rh:
            hh = 3 * hw_ // 4
    return Preprocess((h, w), (rh, rw), (cx - hw_, cy - hh), (2 * hh, 2 * hw_))


def preprocess_image(rgb: np.ndarray, size: int = 512, square_ok: bool = False):
    """uint8 [H,W,3] RGB -> (uint8 [h,w,3] resized+cropped, ``Preprocess``)."""
    rgb = np.asarray(rgb)
    if rgb.ndim != 3 or rgb.shape[2] != 3 or rgb.dtype != np.uint8:
        raise ValueError(f"expected a uint8 [H,W,3] RGB image, got {rgb.dtype} {rgb.shape}")
    if size < 16:
        raise ValueError(f"size must be >= 16, got {size}")
    plan = _plan(rgb.shape[0], rgb.shape[1], size, square_ok)
    rh, rw = plan.resized_hw
    shrink = rh * rw < rgb.shape[0] * rgb.shape[1]
    img = cv2.resize(rgb, (rw, rh), interpolation=cv2.INTER_AREA if shrink else cv2.INTER_CUBIC)
    x0, y0 = plan.crop_xy
    h, w = plan.out_hw
    if h < 16 or w < 16:
        raise ValueError(f"image {rgb.shape[:2]} is too small for size={size}")
    return np.ascontiguousarray(img[y0:y0 + h, x0:x0 + w]), plan


def normalize(rgb: np.ndarray | torch.Tensor) -> torch.Tensor:
    """uint8 [N,H,W,3] -> float32 [N,3,H,W] in [-1, 1]."""
    t = torch.as_tensor(np.asarray(rgb)).permute(0, 3, 1, 2).float()
    return t / 127.5 - 1.0


def _read(item) -> np.ndarray:
    if isinstance(item, (str, os.PathLike)):
        img = cv2.imread(os.fspath(item), cv2.IMREAD_COLOR)
        if img is None:
            raise FileNotFoundError(f"cannot read image {item!r}")
        return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)
    return np.asarray(item)


def load_images(items, size: int = 512, square_ok: bool = False) -> dict:
    """Images (paths or uint8 [H,W,3] RGB arrays) -> the network input.

    Returns ``{"img": float32 [N,3,h,w] normalised, "rgb": uint8 [N,h,w,3], "plans": [Preprocess]}``.
    All images must map to one network size (frames of one camera do).
    """
    items = list(items)
    if not items:
        raise ValueError("no images given")
    rgbs, plans = zip(*(preprocess_image(_read(it), size, square_ok) for it in items))
    shapes = {p.out_hw for p in plans}
    if len(shapes) != 1:
        raise ValueError(f"images map to different network sizes {sorted(shapes)}; "
                         "pass frames of one size")
    rgb = np.stack(rgbs)
    return {"img": normalize(rgb), "rgb": rgb, "plans": list(plans)}


def adjust_intrinsics(K, plan: Preprocess) -> np.ndarray:
    """3x3 intrinsics of the original image -> intrinsics of the network image (float64 [3,3])."""
    K = np.asarray(K, dtype=np.float64)
    if K.shape != (3, 3):
        raise ValueError(f"K must be 3x3, got {K.shape}")
    sx, sy = plan.scale_xy
    x0, y0 = plan.crop_xy
    out = K.copy()
    out[0] *= sx
    out[1] *= sy
    out[0, 2] = (K[0, 2] + 0.5) * sx - 0.5 - x0
    out[1, 2] = (K[1, 2] + 0.5) * sy - 0.5 - y0
    return out


def resize_depth(depth: np.ndarray, plan: Preprocess) -> np.ndarray:
    """A depth map of the original image -> the network grid (nearest, so no mixed depths)."""
    depth = np.asarray(depth, dtype=np.float32)
    if depth.shape != plan.orig_hw:
        raise ValueError(f"depth shape {depth.shape} != image shape {plan.orig_hw}")
    rh, rw = plan.resized_hw
    d = cv2.resize(depth, (rw, rh), interpolation=cv2.INTER_NEAREST)
    x0, y0 = plan.crop_xy
    h, w = plan.out_hw
    return d[y0:y0 + h, x0:x0 + w]


def make_pairs(n: int, scene_graph: str = "complete", symmetrize: bool = True) -> list:
    """Image pairs (i, j) of DUSt3R's scene graphs, as a sorted list (then the reversed pairs).

    ``complete``: all i < j. ``swin-K`` (K=3 default): each i with i+1..i+K, cyclic unless the name
    ends with ``-noncyclic``. ``logwin-K``: each i with i +- 2^0..2^(K-1), cyclic likewise.
    ``oneref-R`` (R=0 default): R with every other image. ``symmetrize`` adds every (j, i).
    """
    if n < 2:
        raise ValueError(f"need at least 2 images, got {n}")
    parts = scene_graph.split("-")
    kind = parts[0]
    cyclic = not scene_graph.endswith("noncyclic")
    arg = int(parts[1]) if len(parts) > 1 and parts[1].isdigit() else None
    edges: set = set()
    if kind == "complete" and len(parts) == 1:
        edges = {(i, j) for i in range(n) for j in range(i + 1, n)}
    elif kind in ("swin", "logwin"):
        k = 3 if arg is None else arg
        if k < 1:
            raise ValueError(f"window size must be >= 1 in {scene_graph!r}")
        offsets = range(1, k + 1) if kind == "swin" else [2 ** e for e in range(k)]
        for i in range(n):
            for off in offsets:
                for j in ((i + off,) if kind == "swin" else (i + off, i - off)):
                    if cyclic:
                        j %= n
                    if 0 <= j < n and j != i:
                        edges.add((min(i, j), max(i, j)))
    elif kind == "oneref":
        ref = 0 if arg is None else arg
        if not 0 <= ref < n:
            raise ValueError(f"reference image {ref} out of range for {n} images")
        edges = {(ref, j) for j in range(n) if j != ref}
        pairs = sorted(edges, key=lambda e: e[1])
        return pairs + [(j, i) for i, j in pairs] if symmetrize else pairs
    else:
        raise ValueError(f"unknown scene graph {scene_graph!r}: complete, swin-K[-noncyclic], "
                         "logwin-K[-noncyclic], oneref-R")
    pairs = sorted(edges)
    return pairs + [(j, i) for i, j in pairs] if symmetrize else pairs

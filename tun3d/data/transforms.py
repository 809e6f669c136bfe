"""Scene transforms of the reference training pipeline, applied to points, boxes and quads alike.

Every transform is ``f(scene, rng) -> new scene`` with ``rng`` a ``numpy.random.Generator``: it
writes into no array it is given, and the new scene shares the arrays it leaves unchanged.
``train_transform(dataset)`` / ``test_transform(dataset)`` chain them with the reference settings
(TUN3D configs, see notes/reference.md section 1 "Data pipeline").

Geometry keys: ``points`` [N,6] (xyz + rgb), ``boxes`` [G,6] axis-aligned (cx,cy,cz,dx,dy,dz),
quads [K,4,3] under ``walls``, ``horizontal``, ``doors``, ``windows``. Per-point keys (indexed
like ``points``): ``points``, ``instance_mask``, ``semantic_mask``, ``superpoints``. Units: metres, z up.
"""
from __future__ import annotations

import numpy as np

__all__ = [
    "POINT_KEYS", "QUAD_KEYS", "orient_walls", "orient_scene_walls", "sample_fraction",
    "sample_count", "random_flip", "rotate_scale_translate", "Pipeline",
    "train_transform", "test_transform",
]

POINT_KEYS = ("points", "instance_mask", "semantic_mask", "superpoints")
QUAD_KEYS = ("walls", "horizontal", "doors", "windows")


def orient_walls(walls, centroid):
    """THE wall-orientation rule (reference LayoutOrientation) -> float32 [W,4,3].

    walls [W,4,3] (any vertex order), centroid [2] or [3] (scene centre; only xy is used), or one
    per wall, [W,2] or [W,3] (the walls of several scenes at once).
    Output ``[a_bottom, b_bottom, a_top, b_top]``: the two lowest vertices are the floor pair,
    ``a_top`` is the upper vertex nearest (xy) to ``a_bottom``, and walking a -> b the centroid is
    on the right (or on the line): cross_z(b - a, centroid - a) <= 0.
    """
    walls = np.asarray(walls, dtype=np.float32)
    if walls.ndim != 3 or walls.shape[1:] != (4, 3):
        raise ValueError(f"walls must have shape [W, 4, 3], got {walls.shape}")
    centroid = np.asarray(centroid, dtype=np.float64)
    if centroid.ndim == 1:
        centroid = centroid[None]
    if centroid.ndim != 2 or centroid.shape[1] not in (2, 3) or centroid.shape[0] not in (1, len(walls)):
        raise ValueError(f"centroid must have 2 or 3 entries, one row or one per wall, got shape "
                         f"{centroid.shape} for {len(walls)} walls")
    if not len(walls):
        return walls.copy()
    order = np.argsort(walls[:, :, 2], axis=1, kind="stable")
    v = np.take_along_axis(walls, order[:, :, None], axis=1).astype(np.float64)
    bottom, top = v[:, :2], v[:, 2:]
    # pair each top vertex with the bottom vertex below it
    straight = (np.linalg.norm(top[:, 0, :2] - bottom[:, 0, :2], axis=1)
                + np.linalg.norm(top[:, 1, :2] - bottom[:, 1, :2], axis=1))
    crossed = (np.linalg.norm(top[:, 0, :2] - bottom[:, 1, :2], axis=1)
               + np.linalg.norm(top[:, 1, :2] - bottom[:, 0, :2], axis=1))
    top = np.where((crossed < straight)[:, None, None], top[:, ::-1], top)
    # centroid strictly on the left of a -> b: swap a and b (bottom and top together)
    d = bottom[:, 1, :2] - bottom[:, 0, :2]
    c = centroid[:, :2] - bottom[:, 0, :2]
    left = (d[:, 0] * c[:, 1] - d[:, 1] * c[:, 0]) > 0
    bottom = np.where(left[:, None, None], bottom[:, ::-1], bottom)
    top = np.where(left[:, None, None], top[:, ::-1], top)
    return np.concatenate([bottom, top], axis=1).astype(np.float32)


def orient_scene_walls(scene, rng=None):
    """Scene with ``walls`` re-ordered by `orient_walls` around the mean of its points' xy."""
    out = dict(scene)
    if "walls" in out:
        out["walls"] = orient_walls(out["walls"], out["points"][:, :2].mean(axis=0)
                                    if len(out["points"]) else np.zeros(2))
    return out


def _take_points(scene, index):
    out = dict(scene)
    for key in POINT_KEYS:
        if key in out:
            out[key] = out[key][index]
    return out


def sample_fraction(scene, rng, min_fraction=0.33):
    """Keep a random fraction U(min_fraction, 1) of the points, without replacement (TUN3DPointSample)."""
    n = len(scene["points"])
    if not 0.0 < min_fraction <= 1.0:
        raise ValueError(f"min_fraction must be in (0, 1], got {min_fraction}")
    keep = int(round(rng.uniform(min_fraction, 1.0) * n))
    return _take_points(scene, rng.choice(n, size=keep, replace=False))


def sample_count(scene, rng, count=100000):
    """Exactly `count` random points: without replacement, or with it when the scene has fewer
    (mmdet3d PointSample)."""
    n = len(scene["points"])
    if count <= 0:
        raise ValueError(f"count must be positive, got {count}")
    if n == 0:
        raise ValueError(f"scene {scene.get('name')!r} has no points to sample")
    return _take_points(scene, rng.choice(n, size=count, replace=count > n))


def _apply_affine(scene, fn_xyz, fn_boxes):
    out = dict(scene)
    out["points"] = scene["points"].copy()
    out["points"][:, :3] = fn_xyz(out["points"][:, :3].astype(np.float64))
    for key in QUAD_KEYS:
        if key in out and len(out[key]):
            out[key] = fn_xyz(out[key].reshape(-1, 3).astype(np.float64)).reshape(-1, 4, 3).astype(np.float32)
    if "boxes" in out and len(out["boxes"]):
        out["boxes"] = fn_boxes(out["boxes"].astype(np.float64)).astype(np.float32)
    return out


def random_flip(scene, rng, p_x=0.5, p_y=0.5):
    """Mirror x -> -x with probability p_x, then y -> -y with probability p_y (RandomFlip3D
    'horizontal' / 'vertical'); walls are re-oriented, since a mirror swaps left and right."""
    flip_x, flip_y = rng.random() < p_x, rng.random() < p_y
    sign = np.array([-1.0 if flip_x else 1.0, -1.0 if flip_y else 1.0, 1.0])
    if not (flip_x or flip_y):
        return dict(scene)

    def boxes(b):
        b[:, :3] *= sign
        return b
    return orient_scene_walls(_apply_affine(scene, lambda x: x * sign, boxes))


def rotate_scale_translate(scene, rng, rot_range=(-0.02, 0.02), scale_range=(0.9, 1.1),
                           translation_std=0.1):
    """Rotate about z by U(rot_range) rad, scale by U(scale_range), translate by N(0, std) per axis
    (GlobalRotScaleTrans, in that order). Boxes stay axis-aligned: their centres rotate and their
    xy sizes become the enclosing box of the rotated box (mmdet3d's rule for yaw-free boxes)."""
    angle = rng.uniform(*rot_range)
    scale = rng.uniform(*scale_range)
    shift = rng.normal(0.0, translation_std, size=3)
    c, s = np.cos(angle), np.sin(angle)
    rot = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])

    def xyz(x):
        return (x @ rot.T) * scale + shift

    def boxes(b):
        size_xy = np.abs(rot[:2, :2]) @ b[:, 3:5].T
        return np.concatenate([xyz(b[:, :3]), size_xy.T * scale, b[:, 5:6] * scale], axis=1)
    return _apply_affine(scene, xyz, boxes)


class Pipeline:
    """Transforms applied in order: ``Pipeline([(fn, kwargs), ...])(scene, rng) -> scene``."""

    def __init__(self, steps):
        self.steps = [(fn, dict(kw)) for fn, kw in steps]

    def __call__(self, scene, rng):
        for fn, kw in self.steps:
            scene = fn(scene, rng, **kw)
        return scene

    def __repr__(self):
        inner = ", ".join(f"{fn.__name__}({kw})" for fn, kw in self.steps)
        return f"Pipeline([{inner}])"


# reference train settings per dataset (TUN3D configs)
_SAMPLING = {"s3dis": (sample_count, {"count": 100000})}
_GEOMETRY = {
    "scannet": {"rot_range": (-0.02, 0.02), "scale_range": (0.9, 1.1), "translation_std": 0.1},
    "s3dis": {"rot_range": (0.0, 0.0), "scale_range": (0.95, 1.05), "translation_std": 0.1},
    "structured3d": {"rot_range": (-0.02, 0.02), "scale_range": (0.85, 1.15), "translation_std": 0.1},
}
_KNOWN = ("scannet", "s3dis", "structured3d", "arkitscenes", "synthetic")


def _dataset_key(dataset):
    if dataset not in _KNOWN:
        raise ValueError(f"unknown dataset {dataset!r}; expected one of {_KNOWN}")
    return "scannet" if dataset in ("synthetic", "arkitscenes") else dataset


def train_transform(dataset):
    """The reference train pipeline of `dataset` (synthetic/arkitscenes use ScanNet's):
    point sampling, flips, rotation/scale/translation, wall orientation around the sampled
    points' centroid (LayoutOrientation). Colours stay 0-255: the model normalises them
    (``(rgb - config.color_mean) / 255`` in ``tun3d.model.collate``, the one place for it)."""
    key = _dataset_key(dataset)
    return Pipeline([
        _SAMPLING.get(key, (sample_fraction, {"min_fraction": 0.33})),
        (random_flip, {"p_x": 0.5, "p_y": 0.5}),
        (rotate_scale_translate, _GEOMETRY[key]),
        (orient_scene_walls, {}),
    ])


def test_transform(dataset):
    """The reference test pipeline: all points, no augmentation (colours as for training)."""
    _dataset_key(dataset)
    return Pipeline([])

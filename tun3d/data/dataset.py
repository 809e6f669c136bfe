"""Common dataset machinery: the scene dict, a seeded Dataset base, `build_dataset`, `collate`.

A scene dict (numpy arrays; metres, z up, floor at z = 0) holds ``name``, ``points`` float32 [N,6]
(xyz + rgb 0-255), ``boxes`` float32 [G,6] (cx,cy,cz,dx,dy,dz), ``labels`` int64 [G] (index into
``classes``), ``walls`` float32 [W,4,3] ([a_bottom, b_bottom, a_top, b_top], centroid on the right
walking a -> b), ``horizontal`` float32 [H,4,3], ``n_quads_eval`` int, ``classes`` tuple[str],
``dataset`` str, and optional ``instance_mask`` / ``semantic_mask`` / ``superpoints`` int64 [N]
(semantic values index ``classes``, ``len(classes)`` = other; superpoints = mesh segment ids).
"""
from __future__ import annotations

import os

import numpy as np
import torch

from .transforms import orient_walls, test_transform, train_transform

__all__ = ["CorruptSceneError", "make_scene", "read_bin", "SceneDataset", "build_dataset",
           "collate", "DATASETS"]

DATASETS = ("scannet", "s3dis", "structured3d", "arkitscenes", "synthetic")


class CorruptSceneError(ValueError):
    """A scene's files exist but cannot be read (wrong size, bad json, inconsistent masks)."""


def read_bin(path, dtype, columns, scene):
    """Raw little-endian array file -> [n, columns] (or [n] when columns is None).

    Raises FileNotFoundError naming the scene when missing, CorruptSceneError when the byte size
    is not a whole number of rows.
    """
    if not os.path.isfile(path):
        raise FileNotFoundError(f"scene {scene!r}: missing file {path}")
    dtype = np.dtype(dtype).newbyteorder("<")
    row = dtype.itemsize * (columns or 1)
    size = os.path.getsize(path)
    if size % row:
        raise CorruptSceneError(f"scene {scene!r}: {path} has {size} bytes, not a multiple of "
                                f"{row} ({columns or 1} x {dtype.name})")
    data = np.fromfile(path, dtype=dtype).astype(dtype.newbyteorder("="), copy=False)
    return data.reshape(-1, columns) if columns else data


def _quads(value, scene, key):
    arr = np.asarray([] if value is None else value, dtype=np.float32)
    if arr.size == 0:
        return np.zeros((0, 4, 3), dtype=np.float32)
    if arr.ndim != 3 or arr.shape[1:] != (4, 3):
        raise CorruptSceneError(f"scene {scene!r}: {key} must be [K, 4, 3], got {arr.shape}")
    return arr


def make_scene(name, points, boxes, labels, walls, horizontal, n_quads_eval, classes, dataset,
               orient=True, **extra):
    """Validated scene dict (dtypes and shapes as in the module doc); walls are put in the
    orientation convention around the points' xy centroid unless orient=False."""
    points = np.ascontiguousarray(points, dtype=np.float32)
    if points.ndim != 2 or points.shape[1] != 6:
        raise CorruptSceneError(f"scene {name!r}: points must be [N, 6], got {points.shape}")
    boxes = np.asarray(boxes, dtype=np.float32).reshape(-1, 6)
    labels = np.asarray(labels, dtype=np.int64).reshape(-1)
    if len(boxes) != len(labels):
        raise CorruptSceneError(f"scene {name!r}: {len(boxes)} boxes but {len(labels)} labels")
    if len(labels) and (labels.min() < 0 or labels.max() >= len(classes)):
        raise CorruptSceneError(f"scene {name!r}: labels outside 0..{len(classes) - 1}")
    walls = _quads(walls, name, "walls")
    if orient and len(walls):
        walls = orient_walls(walls, points[:, :2].mean(axis=0) if len(points) else np.zeros(2))
    scene = {
        "name": str(name), "points": points, "boxes": boxes, "labels": labels, "walls": walls,
        "horizontal": _quads(horizontal, name, "horizontal"), "n_quads_eval": int(n_quads_eval),
        "classes": tuple(classes), "dataset": dataset,
    }
    for key, value in extra.items():
        if key in ("instance_mask", "semantic_mask", "superpoints"):
            value = np.asarray(value, dtype=np.int64).reshape(-1)
            if len(value) != len(points):
                raise CorruptSceneError(f"scene {name!r}: {key} has {len(value)} entries for "
                                        f"{len(points)} points")
        elif key in ("doors", "windows"):
            value = _quads(value, name, key)
        scene[key] = value
    return scene


class SceneDataset(torch.utils.data.Dataset):
    """Base of the readers: ``names`` (one per scene), ``load(index) -> scene dict``.

    ``__getitem__`` returns ``transform(load(index), rng)`` with rng =
    ``numpy.random.default_rng((seed, epoch, index))``: deterministic, and independent of the
    DataLoader worker that reads the item. Call ``set_epoch`` to draw new augmentations: the epoch
    lives in shared memory, so persistent DataLoader workers see it too.
    """

    dataset = ""
    classes: tuple = ()

    def __init__(self, transform=None, seed=0):
        self.transform = transform
        self.seed = int(seed)
        self._epoch = torch.zeros((), dtype=torch.int64).share_memory_()
        self.names: list = []

    def __len__(self):
        return len(self.names)

    def load(self, index):
        raise NotImplementedError

    @property
    def epoch(self) -> int:
        return int(self._epoch)

    def set_epoch(self, epoch):
        self._epoch.fill_(int(epoch))

    def __getitem__(self, index):
        if not -len(self) <= index < len(self):
            raise IndexError(f"index {index} out of range for {len(self)} scenes")
        index = index % len(self)
        scene = self.load(index)
        if self.transform is not None:
            scene = self.transform(scene, np.random.default_rng((self.seed, self.epoch, index)))
        return scene

    def __repr__(self):
        return f"{type(self).__name__}({len(self)} scenes, transform={self.transform!r})"


def build_dataset(name, data_root, split, augment=None, seed=0, **kwargs):
    """Dataset `name` (one of DATASETS) under `data_root` for `split`.

    augment: None = the reference train pipeline for split 'train', else the test pipeline;
    True/False force it; a callable ``(scene, rng) -> scene`` is used as is. Extra kwargs go to the
    reader (e.g. ``info_file`` for scannet/synthetic, ``points_root`` for arkitscenes).
    """
    if name not in DATASETS:
        raise ValueError(f"unknown dataset {name!r}; expected one of {DATASETS}")
    if callable(augment):
        transform = augment
    else:
        train = (split == "train") if augment is None else bool(augment)
        transform = train_transform(name) if train else test_transform(name)
    if name in ("scannet", "synthetic"):
        from .scannet import ScanNetDataset
        return ScanNetDataset(data_root, split, prefix=name, transform=transform, seed=seed, **kwargs)
    if name == "s3dis":
        from .s3dis import S3DISDataset
        return S3DISDataset(data_root, split, transform=transform, seed=seed, **kwargs)
    if name == "structured3d":
        from .structured3d import Structured3DDataset
        return Structured3DDataset(data_root, split, transform=transform, seed=seed, **kwargs)
    from .arkitscenes import ARKitScenesDataset
    return ARKitScenesDataset(data_root, split, transform=transform, seed=seed, **kwargs)


_TENSOR_KEYS = ("points", "boxes", "labels", "walls", "horizontal", "instance_mask",
                "semantic_mask", "superpoints", "doors", "windows")


def collate(scenes):
    """List of scene dicts -> dict of per-scene lists: torch tensors for the array keys
    (points float32 [N_i,6], boxes [G_i,6], labels int64 [G_i], walls [W_i,4,3], ...), plain lists
    for ``name``/``dataset``/``classes``, ``n_quads_eval`` int64 [B]. Keys missing from any scene
    are dropped. Use as ``DataLoader(..., collate_fn=collate)``."""
    if not scenes:
        raise ValueError("collate needs at least one scene")
    keys = set(scenes[0]).intersection(*scenes[1:])
    out = {}
    for key in sorted(keys):
        values = [s[key] for s in scenes]
        if key in _TENSOR_KEYS:
            out[key] = [torch.from_numpy(np.ascontiguousarray(v)) for v in values]
        elif key == "n_quads_eval":
            out[key] = torch.tensor(values, dtype=torch.int64)
        else:
            out[key] = values
    return out

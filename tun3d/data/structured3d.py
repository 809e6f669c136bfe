"""Structured3D in SpatialLM format (layout only: walls, doors, windows).

Tree::

    <root>/pcd/<id>.ply       point cloud (xyz + colours)
    <root>/layout/<id>.txt    SpatialLM layout text (Wall / Door / Window lines)
    <root>/split.csv          columns id,split

Walls become the scene's ``walls``; doors and windows are the two object classes (door 0,
window 1) as axis-aligned boxes of their quads, every extent at least 0.1 m (TUN3D's rule), and
their quads are kept under ``doors`` / ``windows`` for the SpatialLM F1. Colours are min-max
rescaled to 0-255 as TUN3D's converter does.
"""
from __future__ import annotations

import csv
import os

import numpy as np

from ..io.spatiallm import parse_layout
from .dataset import CorruptSceneError, SceneDataset, make_scene

__all__ = ["CLASSES", "MIN_BOX_SIZE", "opening_boxes", "read_point_cloud", "Structured3DDataset"]

CLASSES = ("door", "window")
MIN_BOX_SIZE = 0.1


def opening_boxes(quads):
    """Door/window quads [K,4,3] -> axis-aligned boxes float32 [K,6], each extent >= MIN_BOX_SIZE."""
    quads = np.asarray(quads, dtype=np.float64).reshape(-1, 4, 3)
    lo, hi = quads.min(axis=1), quads.max(axis=1)
    return np.concatenate([(lo + hi) / 2, np.maximum(hi - lo, MIN_BOX_SIZE)], axis=1).astype(np.float32)


def read_point_cloud(path, scene):
    """PLY point cloud -> float32 [N,6] xyz + rgb min-max rescaled to 0-255 (zeros without colours)."""
    import trimesh

    if not os.path.isfile(path):
        raise FileNotFoundError(f"scene {scene!r}: missing point cloud {path}")
    try:
        cloud = trimesh.load(path, process=False)
        xyz = np.asarray(cloud.vertices, dtype=np.float64)
    except Exception as err:  # trimesh raises many types on malformed files
        raise CorruptSceneError(f"scene {scene!r}: cannot read {path}: {err}") from err
    colors = getattr(cloud, "colors", None)
    if colors is None or len(colors) != len(xyz):
        colors = getattr(getattr(cloud, "visual", None), "vertex_colors", None)
    rgb = np.zeros((len(xyz), 3))
    if colors is not None and len(colors) == len(xyz) and len(xyz):
        rgb = np.asarray(colors, dtype=np.float64)[:, :3]
        span = rgb.max() - rgb.min()
        rgb = (rgb - rgb.min()) / span * 255.0 if span > 0 else np.zeros_like(rgb)
    return np.concatenate([xyz, rgb], axis=1).astype(np.float32)


class Structured3DDataset(SceneDataset):
    """Scenes listed for `split` in split.csv. TUN3D calls the test split 'val': split='val'
    reads the rows marked 'test' when no row is marked 'val'."""

    dataset = "structured3d"
    classes = CLASSES

    def __init__(self, data_root, split="train", transform=None, seed=0):
        super().__init__(transform, seed)
        if not os.path.isdir(data_root):
            raise FileNotFoundError(f"data root {data_root!r} does not exist (expected pcd/<id>.ply, "
                                    f"layout/<id>.txt and split.csv)")
        split_csv = os.path.join(data_root, "split.csv")
        if not os.path.isfile(split_csv):
            raise FileNotFoundError(f"split file {split_csv!r} not found (columns id,split)")
        with open(split_csv, newline="") as f:
            rows = list(csv.DictReader(f))
        if rows and not {"id", "split"} <= set(rows[0]):
            raise ValueError(f"{split_csv}: expected columns id,split, got {list(rows[0])}")
        wanted = {split}
        if split == "val" and not any(r["split"] == "val" for r in rows):
            wanted.add("test")
        self.data_root = data_root
        self.names = [r["id"] for r in rows if r["split"] in wanted]

    def load(self, index):
        name = self.names[index]
        points = read_point_cloud(os.path.join(self.data_root, "pcd", f"{name}.ply"), name)
        layout_path = os.path.join(self.data_root, "layout", f"{name}.txt")
        if not os.path.isfile(layout_path):
            raise FileNotFoundError(f"scene {name!r}: missing layout {layout_path}")
        with open(layout_path) as f:
            layout = parse_layout(f.read())
        doors, windows = layout["doors"], layout["windows"]
        boxes = np.concatenate([opening_boxes(doors), opening_boxes(windows)])
        labels = np.r_[np.zeros(len(doors)), np.ones(len(windows))].astype(np.int64)
        return make_scene(name, points, boxes, labels, layout["walls"], None, len(layout["walls"]),
                          CLASSES, self.dataset, doors=doors, windows=windows)

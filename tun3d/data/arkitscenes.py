"""ARKitScenes wall quads from Omni-PQ's annotations (validation split; evaluation only).

Omni-PQ tree (``<root>`` = its ``ARKitScenes/`` folder)::

    <root>/data/annotations/<index>.json      labelling-tool boxes, one thin box per wall
    <root>/data/file.txt                      video_id,annotation index
    <root>/dataset/valid_filtered.txt         validation videos
    <points_root>/<video>/<video>_offline_prepared_data/<video>_pc.npy   (optional) 3DOD points

A box (width = x extent, length = y extent, yaw 0) becomes a vertical quad of width max(dx, dy)
through its centre, normal along the thinner axis. The quad's z range is the scene's [p5, p98] of
point z when a point cloud is given (Omni-PQ's rule; the scene is then shifted so that p5 is
z = 0), else the annotated box's own z range.
"""
from __future__ import annotations

import json
import os

import numpy as np

from .dataset import CorruptSceneError, SceneDataset, make_scene
from .transforms import orient_walls

__all__ = ["read_wall_boxes", "wall_quads", "ARKitScenesDataset"]


def read_wall_boxes(path):
    """Annotation json -> float64 [K,6] (cx,cy,cz,dx,dy,dz); CorruptSceneError naming the file."""
    try:
        with open(path) as f:
            labels = json.load(f)["labels"]
        boxes = [[b["location"]["x"], b["location"]["y"], b["location"]["z"],
                  b["dimension"]["width"], b["dimension"]["length"], b["dimension"]["height"]]
                 for b in (lab["box3d"] for lab in labels)]
    except (OSError, ValueError, KeyError, TypeError) as err:
        raise CorruptSceneError(f"{path}: not an Omni-PQ annotation ({type(err).__name__}: {err})") from err
    boxes = np.asarray(boxes, dtype=np.float64).reshape(-1, 6)
    if not np.all(np.isfinite(boxes)) or np.any(boxes[:, 3:] < 0):
        raise CorruptSceneError(f"{path}: non-finite or negative box values")
    return boxes


def wall_quads(boxes, z_range=None):
    """Wall boxes [K,6] -> quads float32 [K,4,3] ([a_bottom, b_bottom, a_top, b_top], a->b along
    the wall's long axis, not yet oriented). z_range (bottom, top) overrides the boxes' z."""
    boxes = np.asarray(boxes, dtype=np.float64).reshape(-1, 6)
    half = np.max(boxes[:, 3:5], axis=1) / 2
    along_y = boxes[:, 3] <= boxes[:, 4]            # thinner in x: normal x, the wall runs along y
    step = np.where(along_y[:, None], [0.0, 1.0], [1.0, 0.0]) * half[:, None]
    a, b = boxes[:, :2] - step, boxes[:, :2] + step
    if z_range is None:
        z0, z1 = boxes[:, 2] - boxes[:, 5] / 2, boxes[:, 2] + boxes[:, 5] / 2
    else:
        z0, z1 = np.full(len(boxes), float(z_range[0])), np.full(len(boxes), float(z_range[1]))
    quads = np.stack([np.c_[a, z0], np.c_[b, z0], np.c_[a, z1], np.c_[b, z1]], axis=1)
    return quads.astype(np.float32)


def _read_points(path, scene):
    try:
        data = np.load(path)
    except (OSError, ValueError) as err:
        raise CorruptSceneError(f"scene {scene!r}: cannot read {path}: {err}") from err
    if data.ndim != 2 or data.shape[1] < 3:
        raise CorruptSceneError(f"scene {scene!r}: {path} must be [N, >=3], got {data.shape}")
    rgb = data[:, 3:6] if data.shape[1] >= 6 else np.zeros((len(data), 3))
    if len(rgb) and rgb.max() <= 1.0:
        rgb = rgb * 255.0
    return np.c_[data[:, :3], rgb].astype(np.float32)


class ARKitScenesDataset(SceneDataset):
    """Annotated validation videos (empty annotations skipped). Without a point cloud a scene has
    no points; its walls keep the annotation frame and are oriented around their own centre.
    No object boxes (``classes`` is empty): the layout is the only ground truth."""

    dataset = "arkitscenes"
    classes = ()

    def __init__(self, data_root, split="val", points_root=None, transform=None, seed=0):
        super().__init__(transform, seed)
        if split not in ("val", "valid", "test"):
            raise ValueError(f"ARKitScenes walls are annotated for the validation split only, got {split!r}")
        mapping = os.path.join(data_root, "data", "file.txt")
        split_file = os.path.join(data_root, "dataset", "valid_filtered.txt")
        for path in (mapping, split_file):
            if not os.path.isfile(path):
                raise FileNotFoundError(f"{path!r} not found: data_root must be Omni-PQ's ARKitScenes "
                                        f"folder (data/annotations/*.json, data/file.txt, "
                                        f"dataset/valid_filtered.txt)")
        with open(mapping) as f:
            index = dict(line.strip().split(",") for line in f if line.strip())
        with open(split_file) as f:
            videos = sorted(line.strip() for line in f if line.strip())
        self.data_root = data_root
        default_points = os.path.join(data_root, "dataset", "3dod", "Validation")
        self.points_root = points_root or (default_points if os.path.isdir(default_points) else None)
        self.names, self.annotations = [], []
        for video in videos:
            if video not in index:
                continue
            path = os.path.join(data_root, "data", "annotations", f"{index[video]}.json")
            if len(read_wall_boxes(path)):
                self.names.append(video)
                self.annotations.append(path)

    def load(self, i):
        name = self.names[i]
        boxes = read_wall_boxes(self.annotations[i])
        pc = None
        if self.points_root is not None:
            pc = os.path.join(self.points_root, name, f"{name}_offline_prepared_data", f"{name}_pc.npy")
        if pc is None or not os.path.isfile(pc):
            walls = wall_quads(boxes)
            walls = orient_walls(walls, walls.reshape(-1, 3).mean(axis=0)) if len(walls) else walls
            return make_scene(name, np.zeros((0, 6)), [], [], walls, None, len(walls), (),
                              self.dataset, orient=False)
        points = _read_points(pc, name)
        p5, p98 = np.percentile(points[:, 2], [5, 98])
        points[:, 2] -= p5
        return make_scene(name, points, [], [], wall_quads(boxes, (0.0, p98 - p5)), None, len(boxes),
                          (), self.dataset)

"""Exports of predictions and scenes: JSON, PLY point clouds, GLB scenes (trimesh).

All inputs are in the project frame (metres, z up, floor at z = 0); boxes are axis-aligned
(cx, cy, cz, dx, dy, dz), walls are quads [W,4,3] = [a_bottom, b_bottom, a_top, b_top].
"""
import functools
import json
import os

import numpy as np
import torch
import trimesh

from tun3d.io.arrays import as_array

FRAME = "z-up, metres"
# glTF is y-up: (x, y, z) -> (x, z, -y) on every node makes viewers show the scene upright.
Z_UP_TO_Y_UP = np.array([[1, 0, 0, 0], [0, 0, 1, 0], [0, -1, 0, 0], [0, 0, 0, 1]], dtype=np.float64)
WALL_COLOR = (60, 110, 210)
DOOR_COLOR = (190, 120, 60)
WINDOW_COLOR = (80, 200, 220)
_PALETTE = np.array([
    (230, 25, 75), (60, 180, 75), (255, 225, 25), (0, 130, 200), (245, 130, 48), (145, 30, 180),
    (70, 240, 240), (240, 50, 230), (210, 245, 60), (250, 190, 212), (0, 128, 128), (220, 190, 255),
    (170, 110, 40), (255, 250, 200), (128, 0, 0), (170, 255, 195), (128, 128, 0), (255, 215, 180),
    (0, 0, 128), (128, 128, 128)], dtype=np.uint8)


def class_color(label):
    """RGB uint8 [3] of a class label (a fixed 20-colour palette, repeating)."""
    return _PALETTE[int(label) % len(_PALETTE)]


def split_points(points):
    """[N,3] or [N,6] xyz(rgb 0-255) -> (xyz float32 [N,3], rgb uint8 [N,3])."""
    if isinstance(points, torch.Tensor):
        points = points.detach().cpu().numpy()
    points = np.asarray(points, dtype=np.float32)
    if points.ndim != 2 or points.shape[1] not in (3, 6):
        raise ValueError(f"points must have shape [N, 3] or [N, 6], got {points.shape}")
    rgb = points[:, 3:6] if points.shape[1] == 6 else np.full((len(points), 3), 200.0)
    return np.ascontiguousarray(points[:, :3]), np.clip(np.rint(rgb), 0, 255).astype(np.uint8)


def _class_name(class_names, label):
    if not 0 <= label < len(class_names):
        raise ValueError(f"label {label} out of range for {len(class_names)} class_names")
    return str(class_names[label])


def to_json(pred, class_names, path=None):
    """Prediction dict -> JSON-ready dict (also written to `path` when given).

    pred: ``boxes [K,6]``, ``labels [K]``, ``scores [K]`` (default 1), ``walls [W,4,3]`` and
    ``wall_scores [W]`` (default 1), numpy or torch. Output: ``{"boxes": [{"center": [3], "size": [3],
    "yaw": 0.0, "label": str, "label_id": int, "score": float}], "walls": [{"corners": [[x,y,z] x4],
    "score": float}], "frame": "z-up, metres"}``.
    """
    boxes = as_array(pred.get("boxes"), "boxes", np.float64, (6,))
    labels = as_array(pred.get("labels"), "labels", np.int64, ())
    scores = as_array(pred.get("scores", np.ones(len(boxes))), "scores", np.float64, ())
    walls = as_array(pred.get("walls"), "walls", np.float64, (4, 3))
    wall_scores = as_array(pred.get("wall_scores", np.ones(len(walls))), "wall_scores", np.float64, ())
    if not len(boxes) == len(labels) == len(scores):
        raise ValueError("boxes, labels and scores differ in length")
    if len(walls) != len(wall_scores):
        raise ValueError("walls and wall_scores differ in length")
    out = {
        "boxes": [{"center": b[:3].tolist(), "size": b[3:].tolist(), "yaw": 0.0,
                   "label": _class_name(class_names, int(l)), "label_id": int(l), "score": float(s)}
                  for b, l, s in zip(boxes, labels, scores)],
        "walls": [{"corners": q.tolist(), "score": float(s)} for q, s in zip(walls, wall_scores)],
        "frame": FRAME,
    }
    if path is not None:
        with open(path, "w") as f:
            json.dump(out, f, indent=1)
    return out


def from_json(source):
    """Inverse of `to_json`: a dict or a JSON file path -> dict of numpy arrays ``boxes float32 [K,6]``,
    ``labels int64 [K]``, ``scores float32 [K]``, ``class_names_of_boxes`` list[str], ``walls float32
    [W,4,3]``, ``wall_scores float32 [W]``."""
    if isinstance(source, (str, os.PathLike)):
        with open(source) as f:
            source = json.load(f)
    if source.get("frame") != FRAME:
        raise ValueError(f"unexpected frame {source.get('frame')!r}, expected {FRAME!r}")
    boxes = source.get("boxes", [])
    walls = source.get("walls", [])
    return {
        "boxes": np.array([b["center"] + b["size"] for b in boxes], dtype=np.float32).reshape(-1, 6),
        "labels": np.array([b["label_id"] for b in boxes], dtype=np.int64),
        "scores": np.array([b["score"] for b in boxes], dtype=np.float32),
        "class_names_of_boxes": [b["label"] for b in boxes],
        "walls": np.array([w["corners"] for w in walls], dtype=np.float32).reshape(-1, 4, 3),
        "wall_scores": np.array([w["score"] for w in walls], dtype=np.float32),
    }


def write_ply(path, points):
    """Binary little-endian PLY of points [N,3] or [N,6] (xyz metres, rgb 0-255 -> uchar)."""
    xyz, rgb = split_points(points)
    record = np.dtype([("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("red", "u1"), ("green", "u1"), ("blue", "u1")])
    data = np.empty(len(xyz), dtype=record)
    data["x"], data["y"], data["z"] = xyz.T
    data["red"], data["green"], data["blue"] = rgb.T
    header = (f"ply\nformat binary_little_endian 1.0\nelement vertex {len(xyz)}\n"
              "property float x\nproperty float y\nproperty float z\n"
              "property uchar red\nproperty uchar green\nproperty uchar blue\nend_header\n")
    with open(path, "wb") as f:
        f.write(header.encode("ascii"))
        f.write(data.tobytes())


@functools.cache
def _unit_cube():
    """Vertices [8,3] (corners at +-0.5) and outward faces [12,3] of a unit cube."""
    cube = trimesh.creation.box()
    return np.asarray(cube.vertices), np.asarray(cube.faces)


def box_wireframe(box, thickness=0.02):
    """Trimesh of an AABB (cx,cy,cz,dx,dy,dz)'s 12 edges as thin square prisms (12 x 8 vertices,
    12 x 12 triangles), `thickness` metres wide."""
    c, half = np.asarray(box[:3], dtype=np.float64), np.asarray(box[3:], dtype=np.float64) / 2
    centres, extents = [], []
    for axis in range(3):
        others = [a for a in range(3) if a != axis]
        for s0 in (-1, 1):
            for s1 in (-1, 1):
                centre = c.copy()
                centre[others[0]] += s0 * half[others[0]]
                centre[others[1]] += s1 * half[others[1]]
                extent = np.full(3, thickness)
                extent[axis] = 2 * half[axis] + thickness
                centres.append(centre)
                extents.append(extent)
    cube_vertices, cube_faces = _unit_cube()
    vertices = cube_vertices[None] * np.array(extents)[:, None] + np.array(centres)[:, None]  # [12,8,3]
    faces = cube_faces[None] + 8 * np.arange(12)[:, None, None]                              # [12,12,3]
    return trimesh.Trimesh(vertices=vertices.reshape(-1, 3), faces=faces.reshape(-1, 3), process=False)


def quad_mesh(quads):
    """Trimesh of quads [K,4,3] ([a_b, b_b, a_t, b_t]) as 2 triangles each, normals to the right of a->b."""
    quads = np.asarray(quads, dtype=np.float64).reshape(-1, 4, 3)
    base = 4 * np.arange(len(quads))[:, None, None]
    faces = (base + np.array([[0, 1, 3], [0, 3, 2]])).reshape(-1, 3)
    return trimesh.Trimesh(vertices=quads.reshape(-1, 3), faces=faces, process=False)


def _material(rgb, alpha=255):
    color = [*(int(v) for v in rgb), int(alpha)]
    return trimesh.visual.TextureVisuals(material=trimesh.visual.material.PBRMaterial(
        baseColorFactor=color, doubleSided=True, alphaMode="BLEND" if alpha < 255 else "OPAQUE"))


def write_scene_glb(path, points, boxes=None, labels=None, walls=None, class_names=None, doors=None,
                    windows=None, wall_alpha=160, y_up=True):
    """GLB scene (trimesh) -> `path`; returns the trimesh.Scene.

    Geometries: ``points`` (coloured point cloud), one ``box_{i}_{class}`` wireframe per box (thin
    prisms in the class colour), one ``wall_{i}`` / ``door_{i}`` / ``window_{i}`` 2-triangle quad
    per layout element (translucent, double-sided). Coordinates stay in the project frame; with
    `y_up` every node carries `Z_UP_TO_Y_UP` so glTF viewers (y up) show the room upright.
    """
    xyz, rgb = split_points(points)
    boxes = as_array(boxes, "boxes", np.float64, (6,))
    labels = as_array(labels, "labels", np.int64, ())
    if len(labels) != len(boxes):
        raise ValueError(f"labels has {len(labels)} entries for {len(boxes)} boxes")
    if len(boxes) and class_names is None:
        raise ValueError("class_names is required when boxes are given")
    transform = Z_UP_TO_Y_UP if y_up else np.eye(4)
    scene = trimesh.Scene()
    alpha = np.full((len(xyz), 1), 255, dtype=np.uint8)
    scene.add_geometry(trimesh.PointCloud(xyz, colors=np.hstack([rgb, alpha])), geom_name="points",
                       node_name="points", transform=transform)
    for i, (b, l) in enumerate(zip(boxes, labels)):
        mesh = box_wireframe(b)
        mesh.visual = _material(class_color(l))
        name = f"box_{i}_{_class_name(class_names, int(l))}"
        scene.add_geometry(mesh, geom_name=name, node_name=name, transform=transform)
    for kind, quads, color in (("wall", walls, WALL_COLOR), ("door", doors, DOOR_COLOR),
                               ("window", windows, WINDOW_COLOR)):
        for i, q in enumerate(as_array(quads, f"{kind}s", np.float64, (4, 3))):
            mesh = quad_mesh(q)
            mesh.visual = _material(color, wall_alpha)
            scene.add_geometry(mesh, geom_name=f"{kind}_{i}", node_name=f"{kind}_{i}", transform=transform)
    with open(path, "wb") as f:
        f.write(scene.export(file_type="glb"))
    return scene

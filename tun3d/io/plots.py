"""Headless pictures with OpenCV: a bird's-eye view of a scene and an orthographic render of a
trimesh scene (e.g. a GLB written by `write_scene_glb`). No display or GPU needed."""
import math
import os

import cv2
import numpy as np
import trimesh

from tun3d.io.arrays import as_array
from tun3d.io.export import WALL_COLOR, Z_UP_TO_Y_UP, class_color, split_points

_FONT = cv2.FONT_HERSHEY_SIMPLEX


class _Fit:
    """Maps 2D world coordinates [..,2] (metres, y up) into an image of `size` (w, h) with a margin."""

    def __init__(self, xy, size, margin=30):
        lo, hi = (xy.min(0), xy.max(0)) if len(xy) else (np.array([-1.0, -1.0]), np.array([1.0, 1.0]))
        span = np.maximum(hi - lo, 1e-6)
        self.scale = min((size[0] - 2 * margin) / span[0], (size[1] - 2 * margin) / span[1])  # px/m
        self.centre, self.size = (lo + hi) / 2, size

    def __call__(self, xy):
        d = (np.asarray(xy, dtype=np.float64) - self.centre) * self.scale
        return np.stack([self.size[0] / 2 + d[..., 0], self.size[1] / 2 - d[..., 1]], -1)


def _write(path, rgb):
    if not cv2.imwrite(os.fspath(path), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR)):
        raise OSError(f"could not write image {path}")


def _text(img, text, org, color, scale=0.45):
    org = tuple(int(v) for v in org)
    cv2.putText(img, text, org, _FONT, scale, (255, 255, 255), 3, cv2.LINE_AA)
    cv2.putText(img, text, org, _FONT, scale, tuple(int(c) for c in color), 1, cv2.LINE_AA)


def _rect(box):
    """AABB (cx,cy,cz,dx,dy,dz) -> its 4 xy corners [4,2] in drawing order."""
    c, h = box[:2], box[3:5] / 2
    return c + h * np.array([[-1, -1], [1, -1], [1, 1], [-1, 1]])


def bev_png(path, points, boxes=None, labels=None, walls=None, class_names=None, gt=None,
            size=(800, 800), z_max=2.0, point_px=2):
    """Top view (x right, y up) of a scene -> PNG at `path`; returns the RGB uint8 image [h,w,3].

    points [N,3|6] are drawn in their colours (those above `z_max` metres, e.g. the ceiling, are left
    out; None keeps all), walls [W,4,3] as thick lines a->b with a tick towards their right (the
    room side), boxes [B,6] as class-coloured rectangles labelled with class_names[label]; `gt` (dict
    with boxes, labels, walls) is drawn underneath in thin black. A 1 m scale bar sits bottom-left.
    """
    xyz, rgb = split_points(points)
    boxes = as_array(boxes, "boxes", np.float64, (6,))
    labels = as_array(labels, "labels", np.int64, ())
    walls = as_array(walls, "walls", np.float64, (4, 3))
    if len(labels) != len(boxes):
        raise ValueError(f"labels has {len(labels)} entries for {len(boxes)} boxes")
    gt = gt or {}
    gt_boxes = as_array(gt.get("boxes"), "gt['boxes']", np.float64, (6,))
    gt_walls = as_array(gt.get("walls"), "gt['walls']", np.float64, (4, 3))
    if z_max is not None:
        keep = xyz[:, 2] <= z_max
        xyz, rgb = xyz[keep], rgb[keep]
    extent = [xyz[:, :2], walls[:, :, :2].reshape(-1, 2), gt_walls[:, :, :2].reshape(-1, 2)]
    extent += [np.concatenate([_rect(b) for b in bs]) for bs in (boxes, gt_boxes) if len(bs)]
    fit = _Fit(np.concatenate(extent).astype(np.float64), size)
    img = np.full((size[1], size[0], 3), 255, dtype=np.uint8)

    order = np.argsort(xyz[:, 2], kind="stable")                     # higher points drawn last
    uv = np.rint(fit(xyz[order, :2])).astype(np.int64)
    for du in range(point_px):
        for dv in range(point_px):
            u, v = uv[:, 0] + du, uv[:, 1] + dv
            ok = (u >= 0) & (u < size[0]) & (v >= 0) & (v < size[1])
            img[v[ok], u[ok]] = rgb[order][ok]

    def line(p, q, color, width):
        cv2.line(img, tuple(np.rint(p).astype(int)), tuple(np.rint(q).astype(int)), color, width, cv2.LINE_AA)

    for b in gt_boxes:
        cv2.polylines(img, [np.rint(fit(_rect(b))).astype(np.int32)], True, (0, 0, 0), 1, cv2.LINE_AA)
    for q in gt_walls:
        line(fit(q[0, :2]), fit(q[1, :2]), (0, 0, 0), 2)
    for q in walls:
        a, b = q[0, :2], q[1, :2]
        line(fit(a), fit(b), WALL_COLOR, 6)
        direction = (b - a) / max(np.linalg.norm(b - a), 1e-9)
        mid = (a + b) / 2
        line(fit(mid), fit(mid + 0.2 * np.array([direction[1], -direction[0]])), WALL_COLOR, 3)
    for b, l in zip(boxes, labels):
        color = tuple(int(c) for c in class_color(l))
        corners = np.rint(fit(_rect(b))).astype(np.int32)
        cv2.polylines(img, [corners], True, color, 2, cv2.LINE_AA)
        name = str(class_names[int(l)]) if class_names is not None else str(int(l))
        (tw, th), _ = cv2.getTextSize(name, _FONT, 0.45, 1)
        x, y = corners[3]
        cv2.rectangle(img, (int(x) - 1, int(y) - th - 8), (int(x) + tw + 5, int(y)), color, -1)
        cv2.putText(img, name, (int(x) + 2, int(y) - 4), _FONT, 0.45, (0, 0, 0), 1, cv2.LINE_AA)
    bar = fit.scale                                                  # 1 m in pixels
    cv2.line(img, (20, size[1] - 15), (20 + int(round(bar)), size[1] - 15), (0, 0, 0), 3)
    _text(img, "1 m", (24 + int(round(bar)), size[1] - 10), (0, 0, 0))
    _write(path, img)
    return img


def _camera(azim, elev):
    """Orthographic camera (z-up world): right, up, forward unit vectors; forward looks at the scene."""
    a, e = math.radians(azim), math.radians(elev)
    forward = -np.array([math.cos(e) * math.cos(a), math.cos(e) * math.sin(a), math.sin(e)])
    right = np.cross(forward, [0.0, 0.0, 1.0])
    right = right / np.linalg.norm(right) if np.linalg.norm(right) > 1e-9 else np.array([1.0, 0.0, 0.0])
    return right, np.cross(right, forward), forward


def render_png(scene, path, size=(900, 700), azim=-60.0, elev=35.0, y_up=True, point_px=2,
               cull_back_faces=True):
    """Orthographic painter's-algorithm render of a trimesh.Scene (or a GLB/GLTF path) -> PNG.

    Point clouds are drawn as `point_px` squares in their colours, meshes as flat-shaded triangles
    in their material/face colours (alpha-blended when translucent), far to near. The camera looks
    from azimuth `azim` / elevation `elev` degrees in the z-up frame; `y_up` says the scene's nodes
    carry `Z_UP_TO_Y_UP` (as `write_scene_glb` writes them), which is undone first. With
    `cull_back_faces`, triangles facing away from the camera are skipped: wall quads face the room,
    so the walls nearest to the camera vanish and the room is seen like a doll's house. Other
    geometry types are ignored. Returns the RGB uint8 image [h,w,3].
    """
    if not isinstance(scene, trimesh.Scene):
        scene = trimesh.load(scene, force="scene")
    to_z_up = np.linalg.inv(Z_UP_TO_Y_UP) if y_up else np.eye(4)
    right, up, forward = _camera(azim, elev)
    points, point_rgba, tris, tri_rgba, groups = [], [], [], [], []
    n_groups = 0                       # a translucent mesh is blended as one group (no seams), an
    for node in scene.graph.nodes_geometry:   # opaque mesh triangle by triangle
        transform, name = scene.graph[node]
        geom = scene.geometry[name]
        matrix = to_z_up @ transform
        if isinstance(geom, trimesh.PointCloud):
            points.append(trimesh.transform_points(geom.vertices, matrix))
            point_rgba.append(np.asarray(geom.colors, dtype=np.float64).reshape(-1, 4))
        elif isinstance(geom, trimesh.Trimesh) and len(geom.faces):
            tris.append(trimesh.transform_points(geom.vertices, matrix)[geom.faces])
            material = getattr(geom.visual, "material", None)
            if material is not None and getattr(material, "baseColorFactor", None) is not None:
                rgba = np.tile(np.asarray(material.baseColorFactor, dtype=np.float64), (len(geom.faces), 1))
            else:
                rgba = np.asarray(geom.visual.face_colors, dtype=np.float64)
            tri_rgba.append(rgba)
            translucent = rgba[0, 3] < 255 and np.all(rgba == rgba[0])
            groups.append(np.full(len(rgba), n_groups) if translucent else n_groups + np.arange(len(rgba)))
            n_groups += 1 if translucent else len(rgba)
    points = np.concatenate(points) if points else np.zeros((0, 3))
    point_rgba = np.concatenate(point_rgba) if point_rgba else np.zeros((0, 4))
    tris = np.concatenate(tris) if tris else np.zeros((0, 3, 3))
    tri_rgba = np.concatenate(tri_rgba) if tri_rgba else np.zeros((0, 4))
    groups = np.concatenate(groups) if groups else np.zeros(0, dtype=np.int64)

    view = np.stack([right, up], axis=1)                             # [3,2]
    fit = _Fit(np.concatenate([points @ view, tris.reshape(-1, 3) @ view]), size)
    normals = np.cross(tris[:, 1] - tris[:, 0], tris[:, 2] - tris[:, 0])
    normals /= np.maximum(np.linalg.norm(normals, axis=1, keepdims=True), 1e-12)
    facing = normals @ forward
    if cull_back_faces:
        visible = facing < 0
        tris, tri_rgba, facing, groups = tris[visible], tri_rgba[visible], facing[visible], groups[visible]
    colors = tri_rgba[:, :3] * (0.55 + 0.45 * np.abs(facing))[:, None]
    tri_uv = np.rint(fit(tris @ view)).astype(np.int32)
    members = {}
    for t, g in enumerate(groups):
        members.setdefault(int(g), []).append(t)
    group_ids = list(members)
    group_depth = [float(np.mean(tris[members[g]].mean(axis=1) @ forward)) for g in group_ids]
    depth = np.concatenate([points @ forward, group_depth])
    point_uv = np.rint(fit(points @ view)).astype(np.int64)
    img = np.full((size[1], size[0], 3), 255, dtype=np.uint8)
    for k in np.argsort(-depth, kind="stable"):                     # far to near
        if k < len(points):
            u, v = point_uv[k]
            img[max(v, 0):max(v + point_px, 0), max(u, 0):max(u + point_px, 0)] = point_rgba[k, :3]
            continue
        faces = members[group_ids[k - len(points)]]
        uv = tri_uv[faces].reshape(-1, 2)
        (x0, y0), (x1, y1) = np.maximum(uv.min(0), 0), np.minimum(uv.max(0) + 1, [size[0], size[1]])
        if x0 >= x1 or y0 >= y1:
            continue
        roi = img[y0:y1, x0:x1]
        over = roi.copy()
        for t in faces:
            cv2.fillConvexPoly(over, tri_uv[t] - [x0, y0], tuple(float(c) for c in colors[t]))
        alpha = tri_rgba[faces[0], 3] / 255.0
        roi[:] = np.rint(alpha * over + (1 - alpha) * roi).astype(np.uint8)
    _write(path, img)
    return img

"""Camera walks through a synthetic room (ScanNet-like capture) and RGB-D frames rendered along them.

Poses are camera-to-world [4,4] in the OpenCV camera convention (x right, y down, z forward), as
ScanNet's ``pose/<i>.txt``; cameras stay at head height (~1.5 m) in the free floor space and look
around while they walk.
"""
from __future__ import annotations

import numpy as np
import shapely

__all__ = ["SCANNET_K", "SCANNET_SIZE", "OUTSIDE_COLOR", "trajectory", "look_pose", "render_frames"]

# ScanNet's depth/colour-at-depth-resolution intrinsics (fx = fy ~ 577.9 at 640x480)
SCANNET_K = np.array([[577.87, 0.0, 319.5], [0.0, 577.87, 239.5], [0.0, 0.0, 1.0]])
SCANNET_SIZE = (640, 480)  # width, height
OUTSIDE_COLOR = (205, 220, 235)  # what a frame shows through a door or window: nothing, pale sky


def look_pose(eye, yaw, pitch) -> np.ndarray:
    """cam2world [4,4] float64 of a camera at ``eye`` [3] looking along heading ``yaw`` (radians,
    about z from +x) tilted up by ``pitch`` (radians, negative looks down), no roll."""
    forward = np.array([np.cos(pitch) * np.cos(yaw), np.cos(pitch) * np.sin(yaw), np.sin(pitch)])
    right = np.cross(forward, [0.0, 0.0, 1.0])
    right /= np.linalg.norm(right)
    down = np.cross(forward, right)
    pose = np.eye(4)
    pose[:3, :3] = np.stack([right, down, forward], axis=1)
    pose[:3, 3] = eye
    return pose


def _footprints(boxes):
    return shapely.union_all(shapely.box(boxes[:, 0] - boxes[:, 3] / 2, boxes[:, 1] - boxes[:, 4] / 2,
                                         boxes[:, 0] + boxes[:, 3] / 2, boxes[:, 1] + boxes[:, 4] / 2)
                             .tolist() if len(boxes) else [])


def _free_space(scene):
    """-> (floor, passable): ``floor`` is where a camera may stand (0.4 m from walls, 0.25 m from
    anything below head height; less clearance in crowded rooms), ``passable`` where it may move at
    head height (0.3 m from walls, 0.2 m from things taller than 1.3 m; it may pass over a table)."""
    room = shapely.Polygon(scene["floor_polygon"])
    boxes = np.asarray(scene["boxes"], dtype=np.float64).reshape(-1, 6)
    bottom, top = boxes[:, 2] - boxes[:, 5] / 2, boxes[:, 2] + boxes[:, 5] / 2
    low, tall = _footprints(boxes[bottom < 1.8]), _footprints(boxes[(bottom < 1.8) & (top > 1.3)])
    for wall_gap, object_gap in ((0.4, 0.25), (0.3, 0.1), (0.2, 0.0)):
        floor = room.buffer(-wall_gap).difference(low.buffer(object_gap))
        if floor.area > 0.05:
            break
    else:
        floor = room.buffer(-0.1)
    passable = room.buffer(-0.3).difference(tall.buffer(0.2)).union(floor).buffer(1e-6)
    return floor, passable


def _sample_in(region, rng, n) -> np.ndarray:
    x0, y0, x1, y1 = region.bounds
    out = np.empty((0, 2))
    while len(out) < n:
        xy = rng.uniform((x0, y0), (x1, y1), size=(4 * n + 16, 2))
        out = np.concatenate([out, xy[shapely.contains_xy(region, xy[:, 0], xy[:, 1])]])
    return out[:n]


def trajectory(scene: dict, n_frames: int = 60, seed: int = 0, height: float = 1.5) -> np.ndarray:
    """A walk through ``scene`` -> cam2world float32 [n_frames,4,4].

    The path joins 4-7 waypoints of the free floor by straight, unobstructed legs, sampled evenly by
    arc length (legs may pass over low furniture, never through tall
    furniture or walls); the camera heads along the path, sways its view left/right by up to ~70 degrees and
    looks 5-30 degrees down, at ``height`` (m) +- a few cm.
    Needs ``scene["floor_polygon"]`` [P,2] and ``scene["boxes"]`` [G,6] (to walk around furniture).
    """
    if n_frames < 1:
        raise ValueError(f"n_frames must be >= 1, got {n_frames}")
    rng = np.random.default_rng(seed)
    floor, passable = _free_space(scene)
    # waypoints: each next one is, among 48 random free points reachable in a straight line from the
    # last one, the farthest from all waypoints so far, so the walk covers the room (around corners)
    path = [_sample_in(floor, rng, 1)[0]]
    for _ in range(int(rng.integers(4, 8)) - 1):
        cands = _sample_in(floor, rng, 48)
        ok = cands[[passable.contains(shapely.LineString([path[-1], c])) for c in cands]]
        if len(ok):
            gap = np.min(np.linalg.norm(ok[:, None] - np.asarray(path)[None], axis=2), axis=1)
            path.append(ok[int(np.argmax(gap))])
    path = np.asarray(path)
    if len(path) == 1:  # nowhere to walk: turn on the spot
        path = np.stack([path[0], path[0] + 1e-3])
    seg = np.linalg.norm(np.diff(path, axis=0), axis=1)
    arc = np.concatenate([[0.0], np.cumsum(seg)])
    s = np.linspace(0.0, arc[-1], n_frames)
    xy = np.stack([np.interp(s, arc, path[:, 0]), np.interp(s, arc, path[:, 1])], axis=1)
    # heading: direction of the leg being walked, smoothed over about a tenth of the walk
    leg = np.clip(np.searchsorted(arc, s, side="right") - 1, 0, len(seg) - 1)
    d = np.diff(path, axis=0)[leg]
    heading = np.unwrap(np.arctan2(d[:, 1], d[:, 0]))
    win = max(1, n_frames // 10)
    heading = np.convolve(np.pad(heading, (win, win), mode="edge"), np.ones(2 * win + 1) / (2 * win + 1),
                          mode="valid")
    phase = np.linspace(0.0, 1.0, n_frames)
    yaw = heading + np.deg2rad(70) * np.sin(2 * np.pi * rng.uniform(1.0, 2.5) * phase + rng.uniform(0, 2 * np.pi))
    pitch = np.deg2rad(-17.5 + 12.5 * np.sin(2 * np.pi * rng.uniform(0.5, 2.0) * phase + rng.uniform(0, 2 * np.pi)))
    ceiling = float(np.max(scene["walls"][..., 2])) if len(scene.get("walls", [])) else 3.0
    z = np.minimum(height + 0.04 * np.sin(2 * np.pi * 3 * phase) + 0.01 * rng.standard_normal(n_frames),
                   ceiling - 0.3)
    poses = [look_pose((x, y, zz), a, b) for (x, y), zz, a, b in zip(xy, z, yaw, pitch)]
    return np.asarray(poses, dtype=np.float32)


def render_frames(scene: dict, cam2world, K=SCANNET_K, size=SCANNET_SIZE, max_depth: float = 10.0,
                  device="cpu") -> dict:
    """Render RGB-D frames of ``scene["mesh"]`` -> numpy dict ``depth`` float32 [T,H,W] (m, 0 = none),
    ``color`` uint8 [T,H,W,3] (``OUTSIDE_COLOR`` where no surface is hit: through the openings),
    ``face_id`` int32 [T,H,W] (-1 = none)."""
    from kernels.raycast import RayCaster

    mesh = scene["mesh"]
    caster = RayCaster(np.asarray(mesh.vertices, np.float32), np.asarray(mesh.faces, np.int32),
                       np.asarray(mesh.visual.face_colors[:, :3]), device=device)
    out = {"depth": [], "color": [], "face_id": []}
    for pose in np.asarray(cam2world):
        frame = {k: v.cpu().numpy() for k, v in caster.render(K, pose, size[0], size[1], max_depth).items()}
        frame["color"][frame["face_id"] < 0] = OUTSIDE_COLOR
        for key in out:
            out[key].append(frame[key])
    return {k: np.stack(v) if v else np.zeros((0, size[1], size[0]) + ((3,) if k == "color" else ()))
            for k, v in out.items()}

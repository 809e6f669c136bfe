"""Procedural indoor scenes with exact ground truth: rooms, furniture, scan-like point clouds.

``generate_scene(seed)`` builds a room (rectangle, L, T or U floor plan, sometimes one slanted
wall), 2.4-3.2 m high, puts ScanNet-18 furniture in it (against walls or free standing, never
overlapping), doors, windows, curtains and pictures on its walls, meshes it with textured tiles, and
samples a point cloud of what a camera walking through the room sees (shadow rays to the cameras
of a walk; no points inside objects or behind walls), with noise, holes and a dedupe grid.

Doors and windows are openings cut in the wall mesh (the door's casing and leaf, the window's frame
and sill board are the object); outside the room there is nothing, so a camera looking through an
opening gets no depth (``render_frames`` paints it ``OUTSIDE_COLOR``). The wall quads stay the
full wall rectangles (as SceneCAD's), and the floor and ceiling quads cover the floor plan exactly.
"""
from __future__ import annotations

import numpy as np
import shapely
import shapely.affinity
import torch
from shapely.geometry.polygon import orient

from tun3d.data.synthetic.furniture import BUILDERS, ROOM_RECIPES, SCANNET18, WALL_MOUNTED
from tun3d.data.synthetic.mesh import (KIND_CEILING, KIND_FLOOR, KIND_OBJECT, KIND_WALL,
                                       MeshBuilder)
from tun3d.data.synthetic.trajectory import trajectory
from tun3d.data.transforms import orient_walls

__all__ = ["generate_scene", "floor_plan", "floor_quads", "scene_name", "SHAPES"]

SHAPES = ("rect", "L", "T", "U")
ROTATIONS = np.array([[[1, 0], [0, 1]], [[0, -1], [1, 0]], [[-1, 0], [0, -1]], [[0, 1], [-1, 0]]], float)


def floor_plan(rng: np.random.Generator, shape: str | None = None, slanted: bool | None = None):
    """A rectilinear floor polygon 3-10 m across, centred on the origin, clockwise (the room is on
    the right of each edge), optionally with one convex corner cut by a slanted wall."""
    shape = shape or SHAPES[int(rng.integers(len(SHAPES)))]
    if shape not in SHAPES:
        raise ValueError(f"shape must be one of {SHAPES}, got {shape!r}")
    W, D = rng.uniform(3.0, 9.5), rng.uniform(3.0, 8.0)
    if shape == "rect":
        W, D = rng.uniform(3.0, 8.0), rng.uniform(3.0, 6.5)
        poly = shapely.box(0, 0, W, D)
    elif shape == "L":
        W, D = max(W, 4.5), max(D, 4.5)
        a, b = rng.uniform(0.35, 0.6) * W, rng.uniform(0.35, 0.6) * D
        poly = shapely.box(0, 0, W, D).difference(shapely.box(W - a, D - b, W + 1, D + 1))
    elif shape == "T":
        W, D = max(W, 5.0), max(D, 5.0)
        bar, stem = rng.uniform(0.4, 0.6) * D, rng.uniform(0.35, 0.55) * W
        x0 = rng.uniform(0.15, 0.85 - stem / W) * W
        poly = shapely.union(shapely.box(0, D - bar, W, D), shapely.box(x0, 0, x0 + stem, D - bar + 0.5))
    else:  # U: a notch in the middle of one side
        W, D = max(W, 5.5), max(D, 4.5)
        nw, nd = rng.uniform(0.3, 0.45) * W, rng.uniform(0.3, 0.5) * D
        x0 = rng.uniform(0.2, 0.8 - nw / W) * W
        poly = shapely.box(0, 0, W, D).difference(shapely.box(x0, D - nd, x0 + nw, D + 1))
    poly = shapely.simplify(poly, 1e-6)
    if slanted if slanted is not None else rng.random() < 0.3:
        poly = _cut_corner(poly, rng)
    x0, y0, x1, y1 = poly.bounds
    poly = shapely.affinity.translate(poly, -(x0 + x1) / 2, -(y0 + y1) / 2)
    return orient(shapely.simplify(poly, 1e-6), -1.0)


def scene_name(seed: int) -> str:
    """Default scene name of a seed (file names of the written tree)."""
    return f"synthetic{seed:06d}"


def _cut_corner(poly, rng):
    """Cut a convex corner by a diagonal (legs 0.8-1.6 m, under 40% of the adjacent walls)."""
    ring = np.asarray(orient(poly, 1.0).exterior.coords)[:-1]
    n = len(ring)
    convex = []
    for i in range(n):
        (px, py), (qx, qy), (rx, ry) = ring[i - 1], ring[i], ring[(i + 1) % n]
        if (qx - px) * (ry - qy) - (qy - py) * (rx - qx) > 0:
            convex.append(i)
    i = convex[int(rng.integers(len(convex)))]
    p, q, r = ring[i - 1], ring[i], ring[(i + 1) % n]
    la, lb = np.linalg.norm(q - p), np.linalg.norm(r - q)
    leg_a = min(rng.uniform(0.8, 1.6), 0.4 * la)
    leg_b = min(rng.uniform(0.8, 1.6), 0.4 * lb)
    a = q + (p - q) / la * leg_a
    b = q + (r - q) / lb * leg_b
    return poly.difference(shapely.Polygon([a, q, b]).buffer(1e-9, join_style="mitre"))


def _edges(poly):
    """Clockwise edges: list of (a [2], b [2]); the room is on the right walking a -> b."""
    ring = np.asarray(poly.exterior.coords)
    return [(ring[i], ring[i + 1]) for i in range(len(ring) - 1)]


def floor_quads(poly) -> np.ndarray:
    """Cover a simple polygon exactly by a few non-overlapping convex quads -> float64 [Q,4,2].

    The polygon is cut into slabs at its vertices' x (or y, whichever gives fewer pieces): each slab
    piece is a trapezoid (a triangle where two edges meet, given as a quad with its last vertex
    repeated), and neighbouring pieces merge while their union is still a convex quad, so a
    rectilinear plan becomes rectangles (an L two, a T two, a U three). Vertices counter-clockwise,
    from the lowest (then leftmost) one. ``poly``: a valid shapely Polygon without holes (metres).
    """
    if not isinstance(poly, shapely.Polygon) or poly.interiors or not poly.is_valid or poly.area <= 0:
        raise ValueError("floor_quads needs a valid shapely Polygon with an area and no holes")
    best = None
    for axis in (0, 1):
        pieces = _slab_pieces(poly, axis)
        if best is None or len(pieces) < len(best):
            best = pieces
    quads = []
    for ring in best:
        ring = np.roll(ring, -np.lexsort((ring[:, 0], ring[:, 1]))[0], axis=0)
        quads.append(np.concatenate([ring, ring[-1:]]) if len(ring) == 3 else ring)
    return np.asarray(quads, np.float64).reshape(-1, 4, 2)


def _corners(piece) -> np.ndarray:
    """Counter-clockwise corners [K,2] of a polygon: no repeated vertex, none on a straight edge."""
    ring = np.asarray(orient(piece, 1.0).exterior.coords)[:-1]
    while len(ring) > 3:
        into, out = ring - np.roll(ring, 1, axis=0), np.roll(ring, -1, axis=0) - ring
        cross = into[:, 0] * out[:, 1] - into[:, 1] * out[:, 0]
        straight = np.abs(cross) <= 1e-9 * np.linalg.norm(into, axis=1) * np.linalg.norm(out, axis=1)
        if not straight.any():
            break
        ring = np.delete(ring, int(np.argmax(straight)), axis=0)
    return ring


def _slab_pieces(poly, axis):
    """Corners of convex pieces (<= 4 corners) of ``poly`` between consecutive vertex coordinates
    along ``axis``, merged slab to slab while the union stays convex with <= 4 corners."""
    knots = np.unique(np.asarray(poly.exterior.coords)[:, axis])
    x0, y0, x1, y1 = poly.bounds
    done, open_ = [], []
    for lo, hi in zip(knots[:-1], knots[1:]):
        slab = shapely.box(lo, y0 - 1, hi, y1 + 1) if axis == 0 else shapely.box(x0 - 1, lo, x1 + 1, hi)
        cut = shapely.intersection(poly, slab)
        nxt = []
        for piece in getattr(cut, "geoms", [cut]):
            if piece.geom_type != "Polygon" or piece.area <= 1e-12:
                continue
            for k, prev in enumerate(open_):
                union = shapely.union(prev, piece)
                if (union.geom_type == "Polygon" and len(_corners(union)) <= 4
                        and union.convex_hull.area - union.area <= 1e-9 * union.area):
                    piece = union
                    del open_[k]
                    break
            nxt.append(piece)
        done += open_
        open_ = nxt
    return [_corners(p) for p in done + open_]


class _Room:
    """Placement state: floor polygon, height, placed objects and occupied space."""

    def __init__(self, poly, height, rng):
        self.poly, self.height, self.rng = poly, height, rng
        self.objects = []  # dicts: label, parts [(lo, hi, colour)], palette, lo, hi
        self.occupied = []  # (lo, hi) boxes that nothing may intersect (objects + door clearances)
        self._shrunk = {}
        self.axis_edges = []
        for index, (a, b) in enumerate(_edges(poly)):
            e = b - a
            length = float(np.linalg.norm(e))
            if min(abs(e[0]), abs(e[1])) < 1e-9 and length > 0.5:
                e = e / length  # (start, direction, inward normal, length, wall index)
                self.axis_edges.append((a, e, np.array([e[1], -e[0]]), length, index))

    def free(self, lo, hi, margin):
        for olo, ohi in self.occupied:
            if np.all(lo < ohi + margin) and np.all(hi > olo - margin):
                return False
        return True

    def inside(self, lo, hi, clearance):
        """Footprint at least ``clearance`` (m) inside the walls (negative: may touch them)."""
        if clearance not in self._shrunk:
            self._shrunk[clearance] = self.poly.buffer(-clearance + 1e-6, join_style="mitre")
        return self._shrunk[clearance].contains(shapely.box(lo[0], lo[1], hi[0], hi[1]))

    def add(self, label, parts, palette, margin, clearance, keepout=None):
        lo = np.min([p[0] for p in parts], axis=0)
        hi = np.max([p[1] for p in parts], axis=0)
        if not self.inside(lo, hi, clearance) or not self.free(lo, hi, margin):
            return False
        self.objects.append({"label": label, "parts": parts, "palette": palette, "lo": lo, "hi": hi})
        self.occupied.append((lo, hi))
        if keepout is not None:
            self.occupied.append(keepout)
        return True


def _transform(parts, k, origin):
    """Rotate local boxes by k * 90 degrees about z, then shift by origin [2] (metres)."""
    rot = ROTATIONS[k]
    out = []
    for lo, hi, c in parts:
        corners = np.stack([lo[:2], hi[:2]]) @ rot.T + origin
        out.append((np.r_[corners.min(0), lo[2]], np.r_[corners.max(0), hi[2]], c))
    return out


def _facing(direction):
    """k such that the local back (+y) rotated by k * 90 degrees points along ``direction`` [2]."""
    return int(np.argmax(ROTATIONS[:, :, 1] @ direction))


def _place_wall_mounted(room, label, beside=None, tries=30):
    """Hang a door, window, picture or curtain on a random axis-aligned wall (a curtain: ``beside``
    = (edge, s, width) of a window, next to it) -> (edge, s, width) or None. ``s`` is the distance
    of its centre from the wall's start (m); doors and windows record their wall opening."""
    rng = room.rng
    if not room.axis_edges:
        return None
    for _ in range(tries):
        parts, palette, opening = WALL_MOUNTED[label](rng, room.height)
        x0, x1 = min(p[0][0] for p in parts), max(p[1][0] for p in parts)
        if beside is None:
            edge = room.axis_edges[int(rng.integers(len(room.axis_edges)))]
            if edge[3] < x1 - x0 + 0.3:
                continue
            s = rng.uniform(0.15 - x0, edge[3] - 0.15 - x1)
        else:
            edge, s_window, w_window = beside
            s = s_window + rng.choice([-1, 1]) * (w_window / 2 + (x1 - x0) / 2 + 0.03)
            if s + x0 < 0.02 or s + x1 > edge[3] - 0.02:
                continue
        a, e, n, _, index = edge
        world = []
        for lo, hi, c in parts:  # wall frame (along, off the wall, z) -> world
            corners = np.stack([a + e * (s + lo[0]) + n * lo[1], a + e * (s + hi[0]) + n * hi[1]])
            world.append((np.r_[corners.min(0), lo[2]], np.r_[corners.max(0), hi[2]], c))
        keepout = None
        if label == "door":  # keep the way through the door clear
            far = np.stack([a + e * (s + opening[0]), a + e * (s + opening[1]) + n * 0.9])
            keepout = (np.r_[far.min(0), 0.0], np.r_[far.max(0), opening[3]])
        if room.add(label, world, palette, margin=0.01 if beside else 0.05, clearance=-1e-3,
                    keepout=keepout):
            if opening is not None:
                room.objects[-1]["opening"] = (index, s + opening[0], s + opening[1], opening[2], opening[3])
            return edge, s, x1 - x0
    return None


def _place_furniture(room, label, mode, anchor, tries=40):
    rng = room.rng
    for _ in range(tries):
        parts, palette = BUILDERS[label](rng)
        lo = np.min([p[0] for p in parts], axis=0)
        hi = np.max([p[1] for p in parts], axis=0)
        w, back = hi[0] - lo[0], hi[1]
        if mode == "wall" and room.axis_edges:
            a, e, n, length, _ = room.axis_edges[int(rng.integers(len(room.axis_edges)))]
            if length < w + 0.1:
                continue
            s = rng.uniform(0.03 + w / 2, length - 0.03 - w / 2)
            k = _facing(-n)
            origin = a + e * s + n * (rng.uniform(0.02, 0.06) + back)
            clearance = 0.01
        elif mode == "table" and anchor is not None:
            tlo, thi = anchor["lo"], anchor["hi"]
            side = int(rng.integers(4))
            m = ROTATIONS[side][:, 1]  # outward direction of a side of the anchor's footprint
            if anchor["label"] == "desk":
                m = -anchor["back"]
            k = _facing(m)
            centre = (tlo[:2] + thi[:2]) / 2
            half = (thi[:2] - tlo[:2]) / 2
            along = np.array([-m[1], m[0]])
            origin = (centre + m * (np.abs(m) @ half + rng.uniform(0.05, 0.2) - lo[1])
                      + along * rng.uniform(-0.6, 0.6) * (np.abs(along) @ half))
            clearance = 0.05
        else:
            k = int(rng.integers(4))
            x0, y0, x1, y1 = room.poly.bounds
            origin = rng.uniform((x0, y0), (x1, y1))
            clearance = 0.5
        world = _transform(parts, k, origin)
        if room.add(label, world, palette, margin=0.05, clearance=clearance):
            room.objects[-1]["back"] = ROTATIONS[k][:, 1]
            return room.objects[-1]
    return None


def _furnish(room, kind):
    rng = room.rng
    n_doors = 1 + int(rng.random() < 0.25)
    for _ in range(n_doors):
        _place_wall_mounted(room, "door")
    for _ in range(int(rng.integers(0, 4)) if kind != "bathroom" else int(rng.integers(0, 2))):
        placed = _place_wall_mounted(room, "window")
        if placed is not None and rng.random() < 0.4:
            _place_wall_mounted(room, "curtain", beside=placed)
    anchor = None
    for label, (lo, hi), mode in ROOM_RECIPES[kind]:
        for _ in range(int(rng.integers(lo, hi + 1))):
            obj = _place_furniture(room, label, mode, anchor)
            if obj is not None and label in ("table", "desk"):
                anchor = obj
    for _ in range(int(rng.integers(0, 4))):
        _place_wall_mounted(room, "picture")


def _structure_colors(rng):
    wall = np.array([rng.uniform(170, 240), rng.uniform(160, 235), rng.uniform(150, 230)])
    floor = [np.array([150, 110, 70]), np.array([180, 175, 170]), np.array([110, 90, 80]),
             np.array([200, 190, 160])][int(rng.integers(4))] * rng.uniform(0.8, 1.2)
    ceiling = np.full(3, rng.uniform(215, 250))
    return wall, np.clip(floor, 0, 255), ceiling


def _build_mesh(room, rng):
    builder = MeshBuilder(rng)
    wall_c, floor_c, ceil_c = _structure_colors(rng)
    h = room.height
    openings = [o["opening"] for o in room.objects if "opening" in o]
    for w, (a, b) in enumerate(_edges(room.poly)):
        builder.add_rect((a[0], a[1], 0.0), (b[0] - a[0], b[1] - a[1], 0.0), (0.0, 0.0, h),
                         wall_c * rng.uniform(0.93, 1.07), 0.15, KIND_WALL, wall=w,
                         holes=[o[1:] for o in openings if o[0] == w])
    builder.add_horizontal(room.poly, 0.0, True, floor_c, 0.15, KIND_FLOOR, texture=0.12)
    builder.add_horizontal(room.poly, h, False, ceil_c, 0.2, KIND_CEILING, texture=0.05)
    for i, obj in enumerate(room.objects):
        for lo, hi, c in obj["parts"]:
            builder.add_box(lo, hi, obj["palette"][c], 0.06, i, bottom=lo[2] > 1e-6)
    return builder.build()


def _sample_surface(mesh, n, rng):
    """n points uniformly on the mesh surface -> (xyz [n,3] float64, face index [n])."""
    cdf = np.cumsum(mesh.area_faces)
    face = np.minimum(np.searchsorted(cdf, rng.random(n) * cdf[-1], side="right"), len(cdf) - 1)
    r1, r2 = np.sqrt(rng.random(n)), rng.random(n)
    tri = mesh.vertices[mesh.faces[face]].astype(np.float64)
    xyz = (1 - r1)[:, None] * tri[:, 0] + (r1 * (1 - r2))[:, None] * tri[:, 1] + (r1 * r2)[:, None] * tri[:, 2]
    return xyz, face


def generate_scene(seed: int, shape: str | None = None, room_type: str | None = None,
                   slanted: bool | None = None, points_spacing: float = 0.01, max_points: int = 100_000,
                   noise: float = 0.003, holes: float = 5.0, n_views: int = 16, min_object_points: int = 30,
                   with_points: bool = True, name: str | None = None) -> dict:
    """One reproducible synthetic room -> scene dict (common rules), numpy arrays, metres, z up, floor z=0.

    Args:
        seed: everything (plan, furniture, colours, points) follows from it.
        shape: "rect" | "L" | "T" | "U" (default random; bathrooms: rect or L, 3-4.5 m);
            room_type: one of ``ROOM_RECIPES`` (default random); slanted: cut one corner by a
            slanted wall (default: 30 %).
        points_spacing: dedupe grid (m): at most one point per cell; also the target sampling density.
        max_points: cap on the point count (random subset after dedupe).
        noise: std (m) of the gaussian position noise; a point moves 3 std at most.
        holes: mean number of scan holes (0.1-0.4 m radius) in walls, floor and ceiling.
        n_views: camera positions of a walk used as viewpoints for visibility.
        min_object_points: objects with fewer visible points are removed (box and points).
        with_points: False skips the point cloud (mesh and ground truth only, fast).
    Returns:
        the common keys (``horizontal``: the ``floor_quads`` of the plan at z = 0, then the same at
        the ceiling height; ``n_quads_eval`` = walls + 2, the floor and the ceiling counting as one
        annotated polygon each, as SceneCAD's) plus ``mesh`` (trimesh.Trimesh, face colours),
        ``face_kind`` [F] (0 wall, 1 floor, 2 ceiling, 3 object), ``face_instance`` [F] (box
        index, -1 structure), ``face_wall`` [F] (index into ``walls``, -1 otherwise),
        ``floor_polygon`` [P,2] (clockwise), ``height``, ``room_type``, ``parts`` [Q,6] (the
        solid boxes objects are made of, as lo xyz, hi xyz) with ``part_instance`` [Q] (their
        box index), ``openings`` [O,4,3] (the holes doors and windows cut in the walls, as quads
        a_bottom, b_bottom, a_top, b_top along their wall) with ``opening_wall`` [O] (index into
        ``walls``) and ``opening_instance`` [O] (box index; -1 when the object was dropped: the
        hole stays, a doorway without a door), and with points
        ``instance_mask`` [N] (box index, -1 structure), ``semantic_mask`` [N] (class index, -1
        structure), ``point_face`` [N] (mesh face).
    """
    rng = np.random.default_rng(seed)
    room_type = room_type or sorted(ROOM_RECIPES)[int(rng.integers(len(ROOM_RECIPES)))]
    if room_type not in ROOM_RECIPES:
        raise ValueError(f"room_type must be one of {sorted(ROOM_RECIPES)}, got {room_type!r}")
    if room_type == "bathroom" and shape is None:
        shape = ("rect", "L")[int(rng.integers(2))]
    poly = floor_plan(rng, shape, slanted)
    if room_type == "bathroom" and shape in ("rect", "L"):  # 3-4.5 m across, at least 2 m wide
        x0, y0, x1, y1 = poly.bounds
        f = max(min(1.0, rng.uniform(3.0, 4.5) / max(x1 - x0, y1 - y0)), 2.0 / min(x1 - x0, y1 - y0))
        poly = orient(shapely.affinity.scale(poly, f, f, origin=(0, 0)), -1.0)
    height = float(rng.uniform(2.4, 3.2))
    room = _Room(poly, height, rng)
    _furnish(room, room_type)
    mesh, face_kind, face_instance, face_wall = _build_mesh(room, rng)
    edges = _edges(poly)
    walls = np.array([[(a[0], a[1], 0.0), (b[0], b[1], 0.0), (a[0], a[1], height), (b[0], b[1], height)]
                      for a, b in edges], dtype=np.float32)
    quads = floor_quads(poly)
    horizontal = np.concatenate([np.concatenate([quads, np.full((len(quads), 4, 1), z)], axis=2)
                                 for z in (0.0, height)]).astype(np.float32)
    openings = [(o["opening"], i) for i, o in enumerate(room.objects) if "opening" in o]
    opening_quads = []
    for (w, s0, s1, z0, z1), _ in openings:
        a, b = edges[w]
        p0, p1 = (a + (b - a) * s / np.linalg.norm(b - a) for s in (s0, s1))
        opening_quads.append([(*p0, z0), (*p1, z0), (*p0, z1), (*p1, z1)])
    labels = np.array([SCANNET18.index(o["label"]) for o in room.objects], dtype=np.int64)
    boxes = np.array([np.r_[(o["lo"] + o["hi"]) / 2, o["hi"] - o["lo"]] for o in room.objects],
                     dtype=np.float32).reshape(-1, 6)
    scene = {"name": name or scene_name(seed), "points": np.zeros((0, 6), np.float32),
             "boxes": boxes, "labels": labels, "walls": walls, "horizontal": horizontal,
             "n_quads_eval": len(walls) + 2, "classes": SCANNET18, "mesh": mesh,
             "face_kind": face_kind, "face_instance": face_instance, "face_wall": face_wall,
             "floor_polygon": np.asarray(poly.exterior.coords, np.float32)[:-1],
             "height": height, "room_type": room_type,
             "parts": np.array([np.r_[lo, hi] for o in room.objects for lo, hi, _ in o["parts"]],
                               np.float32).reshape(-1, 6),
             "part_instance": np.array([i for i, o in enumerate(room.objects) for _ in o["parts"]], np.int64),
             "openings": np.array(opening_quads, np.float32).reshape(-1, 4, 3),
             "opening_wall": np.array([o[0][0] for o in openings], np.int64),
             "opening_instance": np.array([i for _, i in openings], np.int64)}
    if not with_points:
        return scene
    eyes = trajectory(scene, n_views, seed=int(rng.integers(2**31)))[:, :3, 3]
    points, face = _scan_points(mesh, face_kind, eyes, rng, points_spacing, max_points, noise, holes)
    inst = face_instance[face]
    # objects the walk barely sees are dropped with their points; box indices are compacted
    counts = np.bincount(inst[inst >= 0], minlength=len(boxes))
    keep_obj = counts >= min_object_points
    keep_pt = (inst < 0) | keep_obj[np.maximum(inst, 0)]
    points, face, inst = points[keep_pt], face[keep_pt], inst[keep_pt]
    remap = np.full(len(boxes) + 1, -1, np.int64)
    remap[:-1][keep_obj] = np.arange(int(keep_obj.sum()))
    scene["face_instance"] = np.where(face_instance >= 0, remap[face_instance], -1)
    scene["boxes"], scene["labels"] = boxes[keep_obj], labels[keep_obj]
    kept_parts = keep_obj[scene["part_instance"]]
    scene["parts"], scene["part_instance"] = scene["parts"][kept_parts], remap[scene["part_instance"][kept_parts]]
    scene["opening_instance"] = remap[scene["opening_instance"]]
    scene["points"] = points
    scene["instance_mask"] = np.where(inst >= 0, remap[inst], -1)
    scene["semantic_mask"] = np.r_[labels, -1][np.where(inst >= 0, inst, len(labels))]
    scene["point_face"] = face.astype(np.int64)
    scene["walls"] = orient_walls(walls, points[:, :2].mean(axis=0))
    return scene


def _scan_points(mesh, face_kind, eyes, rng, spacing, max_points, noise, holes):
    """Visible surface samples -> (points float32 [N,6] xyzrgb, face [N])."""
    from kernels.raycast import RayCaster

    n_candidates = int(min(np.ceil(mesh.area / spacing**2), 1.5 * max_points))
    xyz, face = _sample_surface(mesh, n_candidates, rng)
    caster = RayCaster(torch.from_numpy(np.asarray(mesh.vertices, np.float32)),
                       torch.from_numpy(np.asarray(mesh.faces, np.int32)))
    normals = np.asarray(mesh.face_normals, np.float32)[face]
    seen = caster.visible(torch.from_numpy(xyz.astype(np.float32)), torch.from_numpy(eyes.astype(np.float32)),
                          torch.from_numpy(normals), eps=2e-3).numpy()
    xyz, face = xyz[seen], face[seen]
    structure = face_kind[face] != KIND_OBJECT
    n_holes = rng.poisson(holes)
    if n_holes and structure.any():
        centres = xyz[rng.choice(np.flatnonzero(structure), size=n_holes)]
        radii = rng.uniform(0.1, 0.4, n_holes)
        hole = np.zeros(len(xyz), bool)
        for c, r in zip(centres, radii):
            hole |= np.sum((xyz - c) ** 2, axis=1) < r * r
        keep = ~(hole & structure)
        xyz, face = xyz[keep], face[keep]
    cell = np.floor(xyz / spacing).astype(np.int64)
    cell -= cell.min(axis=0)
    dims = cell.max(axis=0) + 1
    _, first = np.unique((cell[:, 0] * dims[1] + cell[:, 1]) * dims[2] + cell[:, 2], return_index=True)
    first = np.sort(first)
    if len(first) > max_points:
        first = np.sort(rng.choice(first, size=max_points, replace=False))
    xyz, face = xyz[first], face[first]
    jitter = rng.standard_normal(xyz.shape)
    jitter *= np.minimum(1.0, 3.0 / np.maximum(np.linalg.norm(jitter, axis=1, keepdims=True), 1e-12))
    xyz = xyz + jitter * noise
    rgb = np.asarray(mesh.visual.face_colors[face, :3], np.float64) + 3.0 * rng.standard_normal((len(face), 3))
    return np.c_[xyz, np.clip(rgb, 0, 255)].astype(np.float32), face

"""Textured triangle meshes of rooms: tiled rectangles, boxes and floor polygons with per-face colours.

Every surface is cut into square-ish tiles; each tile gets its own colour (base colour, per-tile
brightness noise and a checker modulation), so rendered images have structure to match. Faces are
wound so that ``cross(p1 - p0, p2 - p0)`` points to the side a camera may see (out of a box, into
the room for walls, floor and ceiling).
"""
from __future__ import annotations

import numpy as np
import shapely
import trimesh
from shapely.geometry.polygon import orient

__all__ = ["KIND_WALL", "KIND_FLOOR", "KIND_CEILING", "KIND_OBJECT", "MeshBuilder"]

KIND_WALL, KIND_FLOOR, KIND_CEILING, KIND_OBJECT = 0, 1, 2, 3


class MeshBuilder:
    """Accumulates triangles with per-face colour, kind (``KIND_*``), instance id and wall index."""

    def __init__(self, rng: np.random.Generator):
        self.rng = rng
        self._vertices, self._faces, self._colors = [], [], []
        self._instance, self._kind, self._wall = [], [], []
        self._n_vertices = 0

    def _append(self, vertices, faces, colors, kind, instance, wall):
        self._vertices.append(np.asarray(vertices, dtype=np.float64))
        self._faces.append(np.asarray(faces, dtype=np.int64) + self._n_vertices)
        self._colors.append(colors)
        n = len(faces)
        self._kind.append(np.full(n, kind, dtype=np.int64))
        self._instance.append(np.full(n, instance, dtype=np.int64))
        self._wall.append(np.full(n, wall, dtype=np.int64))
        self._n_vertices += len(vertices)

    def _tile_colors(self, base, n_tiles, checker, texture, tris_per_tile=2):
        """Per-triangle colours uint8 [sum(tris_per_tile), 3]: per-tile brightness noise x checker,
        the triangles of a tile alike up to a small jitter."""
        rng = self.rng
        base = np.asarray(base, dtype=np.float64)
        gain = 1.0 + texture * rng.standard_normal(n_tiles)
        gain = gain * np.where(checker, 1.0, 1.0 - 1.5 * texture)
        tint = 1.0 + 0.3 * texture * rng.standard_normal((n_tiles, 3))
        tile = base[None] * gain[:, None] * tint
        tri = np.repeat(tile, tris_per_tile, axis=0)
        tri = tri * (1.0 + 0.02 * rng.standard_normal((len(tri), 1)))
        return np.clip(np.rint(tri), 0, 255).astype(np.uint8)

    def add_rect(self, origin, u, v, color, tile, kind, instance=-1, wall=-1, texture=0.08, holes=()):
        """Rectangle ``origin + s u + t v`` (s, t in [0, 1]) cut in tiles of about ``tile`` metres;
        seen side = ``cross(u, v)``. ``holes``: rectangles (s0, s1, t0, t1), in metres along ``u``
        and ``v``, left open (the tile grid runs along their edges, so the cut is exact)."""
        origin, u, v = (np.asarray(x, dtype=np.float64) for x in (origin, u, v))
        lu, lv = np.linalg.norm(u), np.linalg.norm(v)
        holes = np.asarray(holes, dtype=np.float64).reshape(-1, 4)
        s = _grid(np.r_[0.0, lu, holes[:, 0], holes[:, 1]], tile) / lu
        t = _grid(np.r_[0.0, lv, holes[:, 2], holes[:, 3]], tile) / lv
        nu, nv = len(s) - 1, len(t) - 1
        ss, tt = np.meshgrid(s, t, indexing="ij")
        vertices = origin + ss.reshape(-1, 1) * u + tt.reshape(-1, 1) * v
        i, j = np.meshgrid(np.arange(nu), np.arange(nv), indexing="ij")
        i, j = i.reshape(-1), j.reshape(-1)
        cs, ct = (s[i] + s[i + 1]) / 2 * lu, (t[j] + t[j + 1]) / 2 * lv  # tile centres (m)
        open_ = np.any((cs[:, None] > holes[:, 0]) & (cs[:, None] < holes[:, 1])
                       & (ct[:, None] > holes[:, 2]) & (ct[:, None] < holes[:, 3]), axis=1)
        i, j = i[~open_], j[~open_]
        p00 = i * (nv + 1) + j
        p10, p01, p11 = p00 + (nv + 1), p00 + 1, p00 + nv + 2
        faces = np.stack([np.stack([p00, p10, p11], 1), np.stack([p00, p11, p01], 1)], 1).reshape(-1, 3)
        colors = self._tile_colors(color, len(i), (i + j) % 2 == 0, texture)
        self._append(vertices, faces, colors, kind, instance, wall)

    def add_box(self, lo, hi, color, tile, instance, bottom=True, texture=0.06):
        """Axis-aligned box [lo, hi] (3-vectors, metres) with outward faces; ``bottom=False`` skips
        the face at ``lo.z`` (a box standing on something)."""
        lo, hi = np.asarray(lo, dtype=np.float64), np.asarray(hi, dtype=np.float64)
        dx, dy, dz = hi - lo
        X, Y, Z = np.array([dx, 0, 0]), np.array([0, dy, 0]), np.array([0, 0, dz])
        sides = [((hi[0], lo[1], lo[2]), Y, Z), ((lo[0], lo[1], lo[2]), Z, Y),
                 ((lo[0], hi[1], lo[2]), Z, X), ((lo[0], lo[1], lo[2]), X, Z),
                 ((lo[0], lo[1], hi[2]), X, Y)]
        if bottom:
            sides.append(((lo[0], lo[1], lo[2]), Y, X))
        for origin, u, v in sides:
            self.add_rect(origin, u, v, color, tile, KIND_OBJECT, instance, texture=texture)

    def add_horizontal(self, polygon: shapely.Polygon, z, up, color, tile, kind, texture=0.1):
        """A horizontal polygon at height ``z`` tiled on a grid through its vertices' x and y (so
        an axis-aligned polygon gives whole cells); seen from above when ``up`` else from below."""
        xs = _grid(np.asarray(polygon.exterior.coords)[:, 0], tile)
        ys = _grid(np.asarray(polygon.exterior.coords)[:, 1], tile)
        gx0, gy0 = np.meshgrid(xs[:-1], ys[:-1], indexing="ij")
        gx1, gy1 = np.meshgrid(xs[1:], ys[1:], indexing="ij")
        # no polygon vertex lies inside a cell, so a cell is whole when its corners are in (or on)
        # the polygon and its centre is in it; only cells cut by a slanted edge need clipping
        cover = polygon.buffer(1e-9, join_style="mitre")
        corners = [shapely.contains_xy(cover, x.ravel(), y.ravel())
                   for x, y in ((gx0, gy0), (gx1, gy0), (gx1, gy1), (gx0, gy1))]
        centre = shapely.contains_xy(polygon, ((gx0 + gx1) / 2).ravel(), ((gy0 + gy1) / 2).ravel())
        full = np.logical_and.reduce(corners) & centre
        cut = np.flatnonzero(~full & np.logical_or.reduce(corners))
        parts = shapely.intersection(shapely.box(gx0.flat[cut], gy0.flat[cut], gx1.flat[cut], gy1.flat[cut]),
                                     polygon)
        ix, iy = np.meshgrid(np.arange(len(xs) - 1), np.arange(len(ys) - 1), indexing="ij")
        checker = ((ix + iy) % 2 == 0).ravel()
        # whole cells: two triangles each, vectorised
        k = np.flatnonzero(full)
        x0, y0, x1, y1 = gx0.flat[k], gy0.flat[k], gx1.flat[k], gy1.flat[k]
        ring = np.stack([np.stack([x0, y0], 1), np.stack([x1, y0], 1), np.stack([x1, y1], 1),
                         np.stack([x0, y1], 1)], 1)  # [C,4,2], counter-clockwise
        vertices = [np.c_[ring.reshape(-1, 2), np.full(4 * len(k), z)]]
        base = 4 * np.arange(len(k))[:, None]
        faces = [np.concatenate([base + [0, 1, 2], base + [0, 2, 3]], 1).reshape(-1, 3)]
        keep_checker, counts = [checker[k]], [np.full(len(k), 2)]
        n = 4 * len(k)
        # cells cut by a slanted edge: convex pieces, fan-triangulated
        for c, part in zip(cut, parts):
            if part.area < 1e-6 * (gx1.flat[c] - gx0.flat[c]) * (gy1.flat[c] - gy0.flat[c]):
                continue
            part = shapely.simplify(part if part.geom_type == "Polygon" else part.convex_hull, 1e-7)
            piece = np.asarray(orient(part, 1.0).exterior.coords)[:-1]  # no repeated points
            if len(piece) < 3:
                continue
            vertices.append(np.c_[piece, np.full(len(piece), z)])
            faces.append(np.array([(0, a, a + 1) for a in range(1, len(piece) - 1)]) + n)
            keep_checker.append(checker[c:c + 1])
            counts.append([len(piece) - 2])
            n += len(piece)
        faces = np.concatenate(faces)
        if not up:  # counter-clockwise rings face +z; flip for the ceiling
            faces = faces[:, ::-1]
        keep_checker = np.concatenate(keep_checker)
        colors = self._tile_colors(color, len(keep_checker), keep_checker, texture, np.concatenate(counts))
        self._append(np.concatenate(vertices), faces, colors, kind, -1, -1)

    def build(self):
        """-> (trimesh.Trimesh with face colours, face_kind [F], face_instance [F], face_wall [F])."""
        vertices = np.concatenate(self._vertices).astype(np.float32)
        faces = np.concatenate(self._faces)
        colors = np.concatenate(self._colors)
        mesh = trimesh.Trimesh(vertices=vertices, faces=faces, process=False)
        mesh.visual.face_colors = np.c_[colors, np.full(len(colors), 255, np.uint8)]
        return (mesh, np.concatenate(self._kind), np.concatenate(self._instance),
                np.concatenate(self._wall))


def _grid(coords, tile):
    """Sorted grid lines through every distinct coordinate, refined to steps <= ``tile``."""
    knots = np.unique(coords)  # exact: a grid line must run exactly along an axis-aligned edge
    lines = [knots[:1]]
    for a, b in zip(knots[:-1], knots[1:]):
        n = max(1, int(np.ceil((b - a) / tile - 1e-9)))
        lines.append(np.linspace(a, b, n + 1)[1:])
    return np.concatenate(lines)

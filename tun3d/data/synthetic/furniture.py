"""Furniture of the ScanNet-18 classes as a few boxes each, with class-typical sizes (metres).

Each builder takes a numpy Generator and returns ``(parts, palette)``: ``parts`` a list of
``(lo, hi, colour_index)`` boxes in the object's local frame (footprint centred on the origin,
x = width, y = depth with the back at +y, floor at z = 0) and ``palette`` a list of RGB colours.
Doors, windows, pictures and curtains (``WALL_MOUNTED``) are built in the frame of their wall and
also say which opening they cut in it (doors and windows are holes in the wall mesh).
"""
from __future__ import annotations

import numpy as np

from tun3d.data.scannet import CLASSES as SCANNET18
from tun3d.data.scannet import NYU40_IDS

__all__ = ["SCANNET18", "NYU40_IDS", "BUILDERS", "WALL_MOUNTED", "ROOM_RECIPES"]

# the class list and its raw nyu40 ids live with the ScanNet reader; the structure's nyu40 ids:
NYU40_WALL, NYU40_FLOOR, NYU40_CEILING = 1, 2, 22

WOODS = [(150, 105, 60), (110, 75, 45), (190, 150, 100), (80, 55, 35), (200, 180, 150)]
FABRICS = [(60, 80, 130), (140, 50, 50), (90, 110, 80), (120, 120, 125), (170, 140, 110)]
WHITES = [(235, 235, 230), (220, 225, 230), (245, 240, 235)]
METALS = [(150, 150, 155), (60, 60, 65), (190, 190, 195)]


def _pick(rng, palette):
    c = np.asarray(palette[rng.integers(len(palette))], dtype=np.float64)
    return np.clip(c * rng.uniform(0.85, 1.15, 3), 0, 255)


def _box(x0, y0, z0, x1, y1, z1, c=0):
    return (np.array([x0, y0, z0]), np.array([x1, y1, z1]), c)


def _legs(w, d, h, t, c=0, inset=0.02):
    xs = (-w / 2 + inset, w / 2 - inset - t)
    ys = (-d / 2 + inset, d / 2 - inset - t)
    return [_box(x, y, 0, x + t, y + t, h, c) for x in xs for y in ys]


def bed(rng):
    w, d = rng.uniform(1.0, 1.9), rng.uniform(1.95, 2.2)
    frame, mattress, head = rng.uniform(0.2, 0.35), rng.uniform(0.15, 0.25), rng.uniform(0.8, 1.2)
    parts = [_box(-w / 2, -d / 2, 0, w / 2, d / 2 - 0.06, frame, 0),
             _box(-w / 2 + 0.03, -d / 2 + 0.03, frame, w / 2 - 0.03, d / 2 - 0.09, frame + mattress, 1),
             _box(-w / 2, d / 2 - 0.06, 0, w / 2, d / 2, head, 0),
             _box(-w / 2 + 0.1, d / 2 - 0.5, frame + mattress, w / 2 - 0.1, d / 2 - 0.12,
                  frame + mattress + 0.12, 2)]
    return parts, [_pick(rng, WOODS), _pick(rng, WHITES + FABRICS), _pick(rng, WHITES)]


def chair(rng):
    w, d = rng.uniform(0.42, 0.55), rng.uniform(0.42, 0.55)
    seat_h, back_h, t = rng.uniform(0.42, 0.48), rng.uniform(0.35, 0.5), rng.uniform(0.03, 0.05)
    parts = _legs(w, d, seat_h - 0.05, t) + [
        _box(-w / 2, -d / 2, seat_h - 0.05, w / 2, d / 2, seat_h, 1),
        _box(-w / 2, d / 2 - 0.05, seat_h, w / 2, d / 2, seat_h + back_h, 1)]
    return parts, [_pick(rng, WOODS + METALS), _pick(rng, FABRICS + WOODS)]


def sofa(rng):
    w, d = rng.uniform(1.5, 2.4), rng.uniform(0.8, 0.95)
    base, back, arm = rng.uniform(0.38, 0.45), rng.uniform(0.75, 0.9), rng.uniform(0.55, 0.65)
    aw = rng.uniform(0.12, 0.2)
    parts = [_box(-w / 2 + aw, -d / 2, 0, w / 2 - aw, d / 2 - 0.2, base, 0),
             _box(-w / 2, d / 2 - 0.2, 0, w / 2, d / 2, back, 0),
             _box(-w / 2, -d / 2, 0, -w / 2 + aw, d / 2 - 0.2, arm, 0),
             _box(w / 2 - aw, -d / 2, 0, w / 2, d / 2 - 0.2, arm, 0),
             _box(-w / 2 + aw + 0.02, -d / 2 + 0.02, base, w / 2 - aw - 0.02, d / 2 - 0.22, base + 0.08, 1)]
    return parts, [_pick(rng, FABRICS), _pick(rng, FABRICS)]


def table(rng):
    w, d, h = rng.uniform(0.8, 1.8), rng.uniform(0.7, 1.0), rng.uniform(0.7, 0.78)
    t = rng.uniform(0.04, 0.07)
    return _legs(w, d, h - 0.04, t) + [_box(-w / 2, -d / 2, h - 0.04, w / 2, d / 2, h, 1)], \
        [_pick(rng, WOODS + METALS), _pick(rng, WOODS)]


def desk(rng):
    w, d, h = rng.uniform(1.0, 1.6), rng.uniform(0.6, 0.8), rng.uniform(0.72, 0.78)
    dw = rng.uniform(0.35, 0.45)
    return [_box(-w / 2, -d / 2, h - 0.03, w / 2, d / 2, h, 0),
            _box(-w / 2, -d / 2 + 0.03, 0, -w / 2 + 0.03, d / 2, h - 0.03, 0),
            _box(w / 2 - dw, -d / 2 + 0.03, 0, w / 2, d / 2, h - 0.03, 1)], \
        [_pick(rng, WOODS + WHITES), _pick(rng, WOODS + WHITES)]


def cabinet(rng):
    w, d, h = rng.uniform(0.5, 1.2), rng.uniform(0.4, 0.6), rng.uniform(0.7, 1.1)
    return [_box(-w / 2, -d / 2 + 0.02, 0, w / 2, d / 2, h - 0.03, 0),
            _box(-w / 2, -d / 2, h - 0.03, w / 2, d / 2, h, 1),
            _box(-0.02, -d / 2, h * 0.6, 0.02, -d / 2 + 0.02, h * 0.6 + 0.12, 2)], \
        [_pick(rng, WOODS + WHITES), _pick(rng, WOODS), _pick(rng, METALS)]


def bookshelf(rng):
    w, d, h = rng.uniform(0.7, 1.2), rng.uniform(0.28, 0.4), rng.uniform(1.6, 2.1)
    t = 0.025
    parts = [_box(-w / 2, -d / 2, 0, -w / 2 + t, d / 2, h, 0), _box(w / 2 - t, -d / 2, 0, w / 2, d / 2, h, 0),
             _box(-w / 2 + t, d / 2 - t, 0, w / 2 - t, d / 2, h, 0)]
    n = int(rng.integers(4, 6))
    for z in np.linspace(0.05, h - t, n):
        parts.append(_box(-w / 2 + t, -d / 2, z, w / 2 - t, d / 2 - t, z + t, 0))
        if z < h - 0.3:  # a row of books
            bw = rng.uniform(0.3, 0.9) * (w - 2 * t)
            x0 = -w / 2 + t + rng.uniform(0, w - 2 * t - bw)
            parts.append(_box(x0, -d / 2 + 0.06, z + t, x0 + bw, d / 2 - t,
                              z + t + rng.uniform(0.15, 0.25), 1 + int(rng.integers(2))))
    return parts, [_pick(rng, WOODS), _pick(rng, FABRICS), _pick(rng, FABRICS)]


def counter(rng):
    w, d, h = rng.uniform(1.4, 3.0), rng.uniform(0.55, 0.65), rng.uniform(0.86, 0.92)
    return [_box(-w / 2, -d / 2 + 0.05, 0, w / 2, d / 2, h - 0.04, 0),
            _box(-w / 2, -d / 2, h - 0.04, w / 2, d / 2, h, 1)], \
        [_pick(rng, WOODS + WHITES), _pick(rng, METALS + WHITES)]


def refrigerator(rng):
    w, d, h = rng.uniform(0.6, 0.8), rng.uniform(0.6, 0.75), rng.uniform(1.6, 1.9)
    return [_box(-w / 2, -d / 2 + 0.03, 0, w / 2, d / 2, h, 0),
            _box(-w / 2 + 0.02, -d / 2, 0.05, w / 2 - 0.02, -d / 2 + 0.03, h * 0.6, 0),
            _box(-w / 2 + 0.02, -d / 2, h * 0.6 + 0.02, w / 2 - 0.02, -d / 2 + 0.03, h - 0.05, 0)], \
        [_pick(rng, WHITES + METALS)]


def toilet(rng):
    w, d = rng.uniform(0.36, 0.42), rng.uniform(0.6, 0.72)
    bowl_h, tank_h = rng.uniform(0.38, 0.42), rng.uniform(0.75, 0.85)
    return [_box(-w / 2 + 0.06, -d / 2 + 0.15, 0, w / 2 - 0.06, d / 2 - 0.2, bowl_h - 0.05, 0),
            _box(-w / 2, -d / 2, bowl_h - 0.05, w / 2, d / 2 - 0.2, bowl_h, 0),
            _box(-w / 2 - 0.03, d / 2 - 0.2, bowl_h - 0.1, w / 2 + 0.03, d / 2, tank_h, 0)], \
        [_pick(rng, WHITES)]


def sink(rng):
    w, d, h = rng.uniform(0.5, 0.8), rng.uniform(0.42, 0.55), rng.uniform(0.8, 0.88)
    return [_box(-w / 2, -d / 2 + 0.03, 0, w / 2, d / 2, h - 0.12, 0),
            _box(-w / 2, -d / 2, h - 0.12, w / 2, d / 2, h, 1),
            _box(-0.02, d / 2 - 0.1, h, 0.02, d / 2 - 0.05, h + 0.2, 2)], \
        [_pick(rng, WOODS + WHITES), _pick(rng, WHITES), _pick(rng, METALS)]


def bathtub(rng):
    w, d, h = rng.uniform(1.4, 1.75), rng.uniform(0.7, 0.85), rng.uniform(0.5, 0.6)
    t = 0.08
    return [_box(-w / 2, -d / 2, 0, w / 2, -d / 2 + t, h, 0), _box(-w / 2, d / 2 - t, 0, w / 2, d / 2, h, 0),
            _box(-w / 2, -d / 2 + t, 0, -w / 2 + t, d / 2 - t, h, 0),
            _box(w / 2 - t, -d / 2 + t, 0, w / 2, d / 2 - t, h, 0),
            _box(-w / 2 + t, -d / 2 + t, 0, w / 2 - t, d / 2 - t, 0.15, 1)], \
        [_pick(rng, WHITES), _pick(rng, WHITES)]


def garbagebin(rng):
    w, h = rng.uniform(0.25, 0.4), rng.uniform(0.35, 0.65)
    return [_box(-w / 2, -w / 2, 0, w / 2, w / 2, h, 0)], [_pick(rng, METALS + FABRICS)]


# Wall-mounted things: ``f(rng, h) -> (parts, palette, opening)`` for a wall of height ``h``. The
# parts are boxes in the wall's frame: x along the wall (centred on 0), y the distance from the wall
# into the room (>= 0), z the height above the floor. ``opening`` (x0, x1, z0, z1) is the hole the
# thing needs in the wall (None for things hung on it).
def door(rng, h):
    """A door opening 0.8-1.0 x 2.0-2.15 m with its casing (jambs and head on the room side) and a
    leaf, closed in the opening or swung open by 90 degrees into the room (hinged at either jamb)."""
    w, top = rng.uniform(0.8, 1.0), rng.uniform(2.0, min(2.15, h - 0.25))
    c, cd, t = rng.uniform(0.05, 0.08), rng.uniform(0.012, 0.025), rng.uniform(0.035, 0.045)
    parts = [_box(-w / 2 - c, 0, 0, -w / 2, cd, top), _box(w / 2, 0, 0, w / 2 + c, cd, top),
             _box(-w / 2 - c, 0, top, w / 2 + c, cd, top + c)]
    if rng.random() < 0.5:  # closed
        parts.append(_box(-w / 2, 0, 0, w / 2, t, top - 0.005, 1))
    else:
        hinge = -w / 2 if rng.random() < 0.5 else w / 2 - t
        parts.append(_box(hinge, 0, 0, hinge + t, w - 0.01, top - 0.005, 1))
    return parts, [_pick(rng, WHITES + WOODS), _pick(rng, WOODS + WHITES)], (-w / 2, w / 2, 0.0, top)


def window(rng, h):
    """A window opening 0.7-1.6 m wide from a 0.75-1.0 m sill, framed on the room side (side and top
    bars, a mullion when wider than 1.1 m) above a sill board; no glass (a depth camera sees through)."""
    w, sill = rng.uniform(0.7, 1.6), rng.uniform(0.75, 1.0)
    top = min(sill + rng.uniform(0.9, 1.4), h - 0.3)
    f, fd = rng.uniform(0.04, 0.07), rng.uniform(0.03, 0.05)
    ledge, lt = rng.uniform(0.08, 0.18), rng.uniform(0.025, 0.04)
    parts = [_box(-w / 2 - f, 0, sill, -w / 2, fd, top), _box(w / 2, 0, sill, w / 2 + f, fd, top),
             _box(-w / 2 - f, 0, top, w / 2 + f, fd, top + f),
             _box(-w / 2 - f - 0.03, 0, sill - lt, w / 2 + f + 0.03, ledge, sill, 1)]
    if w > 1.1:
        parts.append(_box(-f / 2, 0, sill, f / 2, fd, top))
    return parts, [_pick(rng, WHITES + METALS), _pick(rng, WHITES + WOODS)], (-w / 2, w / 2, sill, top)


def picture(rng, h):
    w, z0 = rng.uniform(0.3, 1.0), rng.uniform(1.2, 1.5)
    parts = [_box(-w / 2, 0, z0, w / 2, 0.025, z0 + rng.uniform(0.3, 0.7))]
    return parts, [_pick(rng, FABRICS + WOODS)], None


def curtain(rng, h):
    """A curtain 2 cm off the wall (hung beside a window)."""
    w = rng.uniform(0.3, 0.6)
    parts = [_box(-w / 2, 0.02, 0.05, w / 2, 0.1, h - rng.uniform(0.1, 0.25))]
    return parts, [_pick(rng, FABRICS + WHITES)], None


BUILDERS = {"bed": bed, "chair": chair, "sofa": sofa, "table": table, "desk": desk, "cabinet": cabinet,
            "bookshelf": bookshelf, "counter": counter, "refrigerator": refrigerator, "toilet": toilet,
            "sink": sink, "bathtub": bathtub, "garbagebin": garbagebin}
WALL_MOUNTED = {"door": door, "window": window, "picture": picture, "curtain": curtain}

# room type -> [(class, (min, max) count, placement)], placement "wall" (back against a wall),
# "free" (standing in the room) or "table" (chairs around the last table/desk); big things first
ROOM_RECIPES = {
    "bedroom": [("bed", (1, 1), "wall"), ("cabinet", (0, 2), "wall"), ("desk", (0, 1), "wall"),
                ("chair", (0, 1), "table"), ("bookshelf", (0, 1), "wall"), ("garbagebin", (0, 1), "wall")],
    "living": [("sofa", (1, 2), "wall"), ("table", (1, 1), "free"), ("chair", (0, 4), "table"),
               ("bookshelf", (0, 2), "wall"), ("cabinet", (0, 2), "wall"), ("garbagebin", (0, 1), "wall")],
    "kitchen": [("counter", (1, 2), "wall"), ("refrigerator", (1, 1), "wall"), ("sink", (0, 1), "wall"),
                ("table", (0, 1), "free"), ("chair", (0, 4), "table"), ("cabinet", (0, 2), "wall"),
                ("garbagebin", (1, 2), "wall")],
    "bathroom": [("bathtub", (0, 1), "wall"), ("toilet", (1, 1), "wall"), ("sink", (1, 2), "wall"),
                 ("cabinet", (0, 1), "wall"), ("garbagebin", (0, 1), "wall")],
    "office": [("desk", (1, 4), "wall"), ("chair", (1, 4), "table"), ("bookshelf", (0, 2), "wall"),
               ("cabinet", (0, 2), "wall"), ("table", (0, 1), "free"), ("garbagebin", (0, 2), "free")],
}

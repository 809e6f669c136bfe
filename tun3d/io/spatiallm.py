"""SpatialLM layout text (one entity per line; metres, z up, radians), read and written.

    wall_0=Wall(ax,ay,az,bx,by,bz,height,thickness)      bottom edge a->b, extruded up by height
    door_0=Door(wall_0,cx,cy,cz,width,height)             opening centre; width runs along the wall
    window_0=Window(wall_2,cx,cy,cz,width,height)
    bbox_0=Bbox(class_name,cx,cy,cz,angle_z,sx,sy,sz)     centre, yaw, full extents

Quads follow the project convention ``[a_bottom, b_bottom, a_top, b_top]`` (4, 3).
"""
import re

import numpy as np

from tun3d.io.arrays import as_array

_LINE = re.compile(r"^([A-Za-z_]\w*)\s*=\s*([A-Za-z]+)\s*\((.*)\)$")
_MARKERS = ("<|layout_s|>", "<|layout_e|>")
_BAD_NAME = re.compile(r"[\s,()=]")


def _fmt(value, decimals):
    """Shortest fixed-point text of `value` rounded to `decimals` places ('2.8', '0.0', '-5.539')."""
    text = f"{round(float(value), decimals):.{decimals}f}".rstrip("0")
    text = text + "0" if text.endswith(".") else text
    return "0.0" if text == "-0.0" else text


def _height(quads):
    """Mean vertical extent of quads [K,4,3] -> [K] (metres)."""
    return 0.5 * ((quads[:, 2, 2] - quads[:, 0, 2]) + (quads[:, 3, 2] - quads[:, 1, 2]))


def _host_walls(openings, walls):
    """Index of the wall whose bottom segment is nearest (in xy) to each opening's centre -> int [K]."""
    centre = openings.mean(axis=1)[:, None, :2]                       # [K,1,2]
    a, b = walls[None, :, 0, :2], walls[None, :, 1, :2]               # [1,W,2]
    ab = b - a
    t = np.clip(((centre - a) * ab).sum(-1) / np.maximum((ab * ab).sum(-1), 1e-12), 0.0, 1.0)
    dist = np.linalg.norm(centre - (a + t[..., None] * ab), axis=-1)  # [K,W]
    return dist.argmin(axis=1)


def format_layout(walls, boxes=None, labels=None, class_names=None, doors=None, windows=None,
                  box_yaw=None, thickness=0.0, decimals=4):
    """Layout -> SpatialLM text (one line per entity, '\\n'-separated, trailing newline).

    walls [W,4,3] quads (Wall = bottom edge a->b plus mean height); boxes [B,6] (cx,cy,cz,dx,dy,dz)
    with labels [B] into class_names, written as Bbox with angle_z = box_yaw [B] (default 0);
    doors [D,4,3] / windows [Wi,4,3] quads in a wall plane, each attached to the wall whose bottom
    segment is nearest to its centre in xy (width = bottom-edge length, height = mean vertical extent).
    """
    walls = as_array(walls, "walls", np.float64, (4, 3))
    doors = as_array(doors, "doors", np.float64, (4, 3))
    windows = as_array(windows, "windows", np.float64, (4, 3))
    boxes = as_array(boxes, "boxes", np.float64, (6,))
    labels = as_array(labels, "labels", np.int64, ())
    yaw = np.zeros(len(boxes)) if box_yaw is None else as_array(box_yaw, "box_yaw", np.float64, ())
    if len(labels) != len(boxes) or len(yaw) != len(boxes):
        raise ValueError(f"labels ({len(labels)}) and box_yaw ({len(yaw)}) must match boxes ({len(boxes)})")
    if len(boxes) and class_names is None:
        raise ValueError("class_names is required when boxes are given")
    if (len(doors) or len(windows)) and not len(walls):
        raise ValueError("doors/windows need at least one wall to attach to")

    f = lambda v: _fmt(v, decimals)  # noqa: E731
    lines = []
    for i, (q, h) in enumerate(zip(walls, _height(walls))):
        coords = ",".join(f(v) for v in (*q[0], *q[1], h, thickness))
        lines.append(f"wall_{i}=Wall({coords})")
    for kind, quads in (("door", doors), ("window", windows)):
        if not len(quads):
            continue
        hosts = _host_walls(quads, walls)
        widths = np.linalg.norm(quads[:, 1] - quads[:, 0], axis=1)
        for i, (q, k, w, h) in enumerate(zip(quads, hosts, widths, _height(quads))):
            coords = ",".join(f(v) for v in (*q.mean(axis=0), w, h))
            lines.append(f"{kind}_{i}={kind.capitalize()}(wall_{k},{coords})")
    for i, (box, label, angle) in enumerate(zip(boxes, labels, yaw)):
        label = int(label)
        if not 0 <= label < len(class_names):
            raise ValueError(f"label {label} out of range for {len(class_names)} class_names")
        name = str(class_names[label])
        if not name or _BAD_NAME.search(name):
            raise ValueError(f"class name {name!r} cannot be written (no spaces, commas, '(', ')', '=')")
        coords = ",".join(f(v) for v in (*box[:3], angle, *box[3:]))
        lines.append(f"bbox_{i}=Bbox({name},{coords})")
    return "".join(line + "\n" for line in lines)


def _floats(args, n):
    """Exactly n finite floats from a list of strings, else None."""
    if len(args) != n:
        return None
    try:
        values = [float(a) for a in args]
    except ValueError:
        return None
    return values if all(np.isfinite(values)) else None


def _opening_quad(wall, centre, width, height):
    """Quad [4,3] of an opening centred at `centre` in the plane of `wall` [4,3], a->b like the wall."""
    u = wall[1] - wall[0]
    u[2] = 0.0
    u /= np.linalg.norm(u)
    half_u, half_z = 0.5 * width * u, np.array([0.0, 0.0, 0.5 * height])
    return np.stack([centre - half_u - half_z, centre + half_u - half_z,
                     centre - half_u + half_z, centre + half_u + half_z])


def parse_layout(text):
    """SpatialLM text -> dict of numpy arrays.

    Returns walls float32 [W,4,3], wall_names list[str], wall_thickness float32 [W];
    doors / windows float32 [K,4,3] (quads in the host wall's plane, a->b along the wall) with
    door_wall / window_wall int64 [K] (index into walls); boxes float32 [B,6] (cx,cy,cz,sx,sy,sz:
    extents in the box frame), box_yaw float32 [B] (radians about z), box_classes list[str];
    n_skipped: lines that were not blank but were not understood (unknown entity, wrong argument
    count, bad number) plus doors/windows whose wall is unknown or degenerate (SpatialLM skips those).
    Blank lines and the <|layout_s|>/<|layout_e|> markers are ignored.
    """
    if not isinstance(text, str):
        raise TypeError(f"text must be a str, got {type(text).__name__}")
    for marker in _MARKERS:
        text = text.replace(marker, "\n")
    walls, wall_names, thickness, openings = [], [], [], []
    boxes, yaws, classes = [], [], []
    skipped = 0
    for raw in text.splitlines():
        line = raw.strip()
        if not line:
            continue
        match = _LINE.match(line)
        kind = match.group(2).lower() if match else None
        args = [a.strip() for a in match.group(3).split(",")] if match else []
        if kind == "wall" and (v := _floats(args, 8)) is not None:
            a, b, h = np.array(v[0:3]), np.array(v[3:6]), v[6]
            walls.append(np.stack([a, b, a + [0, 0, h], b + [0, 0, h]]))
            wall_names.append(match.group(1))
            thickness.append(v[7])
        elif kind in ("door", "window") and (v := _floats(args[1:], 5)) is not None:
            openings.append((kind, args[0], np.array(v[0:3]), v[3], v[4]))
        elif kind == "bbox" and len(args) == 8 and args[0] and (v := _floats(args[1:], 7)) is not None:
            boxes.append(v[0:3] + v[4:7])
            yaws.append(v[3])
            classes.append(args[0])
        else:
            skipped += 1

    index = {name: i for i, name in enumerate(wall_names)}  # a repeated name refers to the last wall
    out = {"door": ([], []), "window": ([], [])}
    for kind, wall_name, centre, width, height in openings:
        k = index.get(wall_name)
        if k is None or np.linalg.norm(walls[k][1, :2] - walls[k][0, :2]) < 1e-9:
            skipped += 1
            continue
        out[kind][0].append(_opening_quad(walls[k], centre, width, height))
        out[kind][1].append(k)

    def quads(lst):
        return np.asarray(lst, dtype=np.float32).reshape(-1, 4, 3)

    return {
        "walls": quads(walls), "wall_names": wall_names,
        "wall_thickness": np.asarray(thickness, dtype=np.float32),
        "doors": quads(out["door"][0]), "door_wall": np.asarray(out["door"][1], dtype=np.int64),
        "windows": quads(out["window"][0]), "window_wall": np.asarray(out["window"][1], dtype=np.int64),
        "boxes": np.asarray(boxes, dtype=np.float32).reshape(-1, 6),
        "box_yaw": np.asarray(yaws, dtype=np.float32),
        "box_classes": classes,
        "n_skipped": skipped,
    }

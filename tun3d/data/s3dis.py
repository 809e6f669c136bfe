"""S3DIS: converter from the Stanford tree (mmdet3d export + TUN3D wall quads) and reader.

Input: ``Stanford3dDataset_v1.2_Aligned_Version/Area_<k>/<room>/Annotations/<class>_<i>.txt``
(one instance per file, lines ``x y z r g b``). Output tree (read by `S3DISDataset`)::

    <out>/points/Area_<k>_<room>.bin          float32 [N,6], xyz shifted so that its minimum is 0
    <out>/instance_mask/Area_<k>_<room>.bin   int64 [N], instances from 1 (one per file)
    <out>/semantic_mask/Area_<k>_<room>.bin   int64 [N], 13-class index (SEMANTIC_CLASSES)
    <out>/s3dis_infos_Area_<k>.pkl            mmdet3d v1.1 items + layout_verts, horizontal_quads,
                                              n_quads_eval

CLI: ``python -m tun3d.data.s3dis convert --root DIR --out DIR [--areas 1 2 ...] [--workers N]``.
"""
from __future__ import annotations

import argparse
import glob
import io
import os
import pickle
import re
import sys

import numpy as np

from .dataset import CorruptSceneError, SceneDataset, make_scene, read_bin

__all__ = ["CLASSES", "SEMANTIC_CLASSES", "DETECTION_IDS", "SPLITS", "read_instance_file",
           "wall_quad", "convert_room", "convert", "S3DISDataset", "main"]

SEMANTIC_CLASSES = ("ceiling", "floor", "wall", "beam", "column", "window", "door", "table",
                    "chair", "sofa", "bookcase", "board", "clutter")
CLASSES = ("table", "chair", "sofa", "bookcase", "board")
DETECTION_IDS = (7, 8, 9, 10, 11)
SPLITS = {"train": (1, 2, 3, 4, 6), "val": (5,), "test": (5,)}
ROOT_NAME = "Stanford3dDataset_v1.2_Aligned_Version"

_SEM_TO_CLASS = np.full(len(SEMANTIC_CLASSES), len(CLASSES), dtype=np.int64)
_SEM_TO_CLASS[list(DETECTION_IDS)] = np.arange(len(CLASSES))
_NUMERIC = re.compile(rb"[^0-9eE+\-. \t\r\n]")


def read_instance_file(path):
    """One ``Annotations/<class>_<i>.txt`` -> float32 [n,6]. Bytes that cannot be part of a number
    become spaces (the known stray byte of Area_5/hallway_6/ceiling_1.txt, as mmdet3d patches it);
    rows that still do not hold 6 numbers raise CorruptSceneError naming the file."""
    with open(path, "rb") as f:
        text = _NUMERIC.sub(b" ", f.read())
    try:
        data = np.loadtxt(io.BytesIO(text), dtype=np.float32, ndmin=2)
    except ValueError as err:
        raise CorruptSceneError(f"{path}: {err}") from err
    if data.size == 0:
        return np.zeros((0, 6), dtype=np.float32)
    if data.shape[1] != 6:
        raise CorruptSceneError(f"{path}: rows have {data.shape[1]} values, expected 6 (x y z r g b)")
    return data


def wall_quad(xyz, horizontal, z_range):
    """Quad [4,3] from an instance's points [n,3]: its AABB with one extent collapsed to the
    centre plane (the thinner of x/y for a wall, z for floor/ceiling), corner z clamped to z_range.
    Vertices sorted by z (walls) / [(-x,-y), (+x,-y), (-x,+y), (+x,+y)] (horizontal)."""
    lo, hi = xyz.min(axis=0).astype(np.float64), xyz.max(axis=0).astype(np.float64)
    centre = (lo + hi) / 2
    if horizontal:
        z = np.clip(centre[2], *z_range)
        return np.array([[lo[0], lo[1], z], [hi[0], lo[1], z], [lo[0], hi[1], z], [hi[0], hi[1], z]])
    along = 0 if hi[0] - lo[0] >= hi[1] - lo[1] else 1
    a, b = centre.copy(), centre.copy()
    a[along], b[along] = lo[along], hi[along]
    z0, z1 = np.clip([lo[2], hi[2]], *z_range)
    return np.array([[a[0], a[1], z0], [b[0], b[1], z0], [a[0], a[1], z1], [b[0], b[1], z1]])


def convert_room(room_dir):
    """One room folder -> (points float32 [N,6] shifted to min 0, semantic int64 [N] (13-class),
    instance int64 [N], info item), or None when the room has no wall instance."""
    files = sorted(glob.glob(os.path.join(room_dir, "Annotations", "*.txt")))
    if not files:
        raise FileNotFoundError(f"{room_dir}: no Annotations/*.txt")
    parts, sem, ins, kinds = [], [], [], []
    for k, path in enumerate(files):
        cls = os.path.basename(path).rsplit("_", 1)[0]
        label = SEMANTIC_CLASSES.index(cls) if cls in SEMANTIC_CLASSES else SEMANTIC_CLASSES.index("clutter")
        data = read_instance_file(path)
        parts.append(data)
        sem.append(np.full(len(data), label, dtype=np.int64))
        ins.append(np.full(len(data), k + 1, dtype=np.int64))
        kinds.append(label)
    points = np.concatenate(parts)
    points[:, :3] -= points[:, :3].min(axis=0)
    semantic, instance = np.concatenate(sem), np.concatenate(ins)
    z_range = tuple(np.quantile(points[:, 2], [0.005, 0.995]))
    instances, walls, horizontal = [], [], []
    for k, label in enumerate(kinds):
        xyz = points[instance == k + 1, :3]
        if not len(xyz):
            continue
        if label in DETECTION_IDS:
            lo, hi = xyz.min(axis=0).astype(np.float64), xyz.max(axis=0).astype(np.float64)
            instances.append({"bbox_3d": [*((lo + hi) / 2), *(hi - lo)],
                              "bbox_label_3d": DETECTION_IDS.index(label)})
        elif SEMANTIC_CLASSES[label] == "wall":
            walls.append(wall_quad(xyz, False, z_range))
        elif SEMANTIC_CLASSES[label] in ("floor", "ceiling"):
            horizontal.append(wall_quad(xyz, True, z_range))
    if not walls:
        return None
    area, room = os.path.basename(os.path.dirname(room_dir)), os.path.basename(room_dir)
    name = f"{area}_{room}"
    info = {
        "lidar_points": {"num_pts_feats": 6, "lidar_path": f"{name}.bin"},
        "pts_instance_mask_path": f"{name}.bin", "pts_semantic_mask_path": f"{name}.bin",
        "instances": instances, "layout_verts": np.asarray(walls).tolist(),
        "horizontal_quads": np.asarray(horizontal).reshape(-1, 4, 3).tolist(),
        "n_quads_eval": len(walls) + len(horizontal),
    }
    return points, semantic, instance, info


def _stanford_root(root):
    nested = os.path.join(root, ROOT_NAME)
    base = nested if os.path.isdir(nested) else root
    if not glob.glob(os.path.join(base, "Area_*")):
        raise FileNotFoundError(f"{root!r} holds no Area_<k> folders (expected {ROOT_NAME}/Area_1/"
                                f"<room>/Annotations/*.txt, or that folder itself)")
    return base


def _convert_one(args):
    room_dir, out = args
    try:
        result = convert_room(room_dir)
    except Exception as err:  # reported and skipped: one broken room must not stop the conversion
        return room_dir, None, f"{type(err).__name__}: {err}"
    if result is None:
        return room_dir, None, None
    points, semantic, instance, info = result
    name = info["lidar_points"]["lidar_path"]
    for folder, arr in (("points", points), ("instance_mask", instance), ("semantic_mask", semantic)):
        arr.tofile(os.path.join(out, folder, name))
    return room_dir, info, None


def convert(root, out, areas=(1, 2, 3, 4, 5, 6), workers=1, progress=True):
    """Stanford tree -> preprocessed tree, one ``s3dis_infos_Area_<k>.pkl`` per area. Returns
    {"converted": {area: n}, "no_walls": [room], "broken": [(room, reason)]}."""
    from tqdm import tqdm

    base = _stanford_root(root)
    for folder in ("points", "instance_mask", "semantic_mask"):
        os.makedirs(os.path.join(out, folder), exist_ok=True)
    rooms = {a: sorted(d for d in glob.glob(os.path.join(base, f"Area_{a}", "*")) if os.path.isdir(d))
             for a in areas}
    jobs = [(r, out) for a in areas for r in rooms[a]]
    if workers > 1:
        from multiprocessing import Pool
        with Pool(workers) as pool:
            outcomes = list(tqdm(pool.imap(_convert_one, jobs), total=len(jobs), disable=not progress,
                                 desc="s3dis"))
    else:
        outcomes = [_convert_one(j) for j in tqdm(jobs, disable=not progress, desc="s3dis")]
    info_of = {room: info for room, info, _ in outcomes}
    report = {"converted": {}, "no_walls": [], "broken": []}
    for room, info, error in outcomes:
        if error is not None:
            report["broken"].append((room, error))
        elif info is None:
            report["no_walls"].append(room)
    categories = {name: i for i, name in enumerate(CLASSES)}
    for a in areas:
        data_list = [info_of[r] for r in rooms[a] if info_of.get(r) is not None]
        report["converted"][a] = len(data_list)
        with open(os.path.join(out, f"s3dis_infos_Area_{a}.pkl"), "wb") as f:
            pickle.dump({"metainfo": {"categories": categories, "dataset": "s3dis",
                                      "info_version": "1.1"}, "data_list": data_list}, f)
    return report


class S3DISDataset(SceneDataset):
    """Rooms of a converted S3DIS tree; split 'train' = Areas 1,2,3,4,6, 'val'/'test' = Area 5,
    'Area_<k>' = one area, or pass ``info_file`` (absolute, or relative to data_root).

    Scene dict as `make_scene` plus ``instance_mask`` and ``semantic_mask`` (index into CLASSES,
    5 = other) when the mask files exist.
    """

    dataset = "s3dis"
    classes = CLASSES

    def __init__(self, data_root, split="train", info_file=None, transform=None, seed=0):
        super().__init__(transform, seed)
        if not os.path.isdir(data_root):
            raise FileNotFoundError(f"data root {data_root!r} does not exist (expected a converted "
                                    f"S3DIS tree with points/ and s3dis_infos_Area_<k>.pkl)")
        self.data_root = data_root
        if info_file is not None:
            paths = [info_file if os.path.isabs(info_file) else os.path.join(data_root, info_file)]
        else:
            match = re.fullmatch(r"Area_(\d)", split)
            if split not in SPLITS and not match:
                raise ValueError(f"unknown S3DIS split {split!r}; expected train, val, test or Area_<k>")
            areas = (int(match.group(1)),) if match else SPLITS[split]
            paths = [os.path.join(data_root, f"s3dis_infos_Area_{a}.pkl") for a in areas]
        self.items = []
        for path in paths:
            if not os.path.isfile(path):
                raise FileNotFoundError(f"S3DIS info file {path!r} not found (run `python -m "
                                        f"tun3d.data.s3dis convert` or pass info_file=...)")
            with open(path, "rb") as f:
                try:
                    self.items += list(pickle.load(f)["data_list"])
                except (pickle.UnpicklingError, EOFError, KeyError, TypeError) as err:
                    raise CorruptSceneError(f"{path!r} is not an info pickle with a 'data_list'") from err
        self.names = [os.path.splitext(it["lidar_points"]["lidar_path"])[0] for it in self.items]

    def load(self, index):
        item, name = self.items[index], self.names[index]
        points = read_bin(os.path.join(self.data_root, "points", item["lidar_points"]["lidar_path"]),
                          np.float32, 6, name)
        extra = {}
        for key in ("instance_mask", "semantic_mask"):
            rel = item.get(f"pts_{key}_path")
            path = os.path.join(self.data_root, key, rel) if rel else None
            if path and os.path.isfile(path):
                extra[key] = read_bin(path, np.int64, None, name)
        if "semantic_mask" in extra:
            sem = extra["semantic_mask"]
            if sem.min(initial=0) < 0 or sem.max(initial=0) >= len(SEMANTIC_CLASSES):
                raise CorruptSceneError(f"scene {name!r}: semantic mask outside 0..12")
            extra["semantic_mask"] = _SEM_TO_CLASS[sem]
        instances = item.get("instances", [])
        return make_scene(name, points, [i["bbox_3d"] for i in instances],
                          [int(i["bbox_label_3d"]) for i in instances], item.get("layout_verts"),
                          item.get("horizontal_quads"), item.get("n_quads_eval", 0), CLASSES,
                          self.dataset, **extra)


def main(argv=None):
    parser = argparse.ArgumentParser(prog="python -m tun3d.data.s3dis", description="S3DIS tools.")
    sub = parser.add_subparsers(dest="command", required=True)
    conv = sub.add_parser("convert", help="Stanford3dDataset_v1.2_Aligned_Version -> preprocessed tree")
    conv.add_argument("--root", required=True, help=f"{ROOT_NAME} (or its parent)")
    conv.add_argument("--out", required=True)
    conv.add_argument("--areas", type=int, nargs="+", default=[1, 2, 3, 4, 5, 6])
    conv.add_argument("--workers", type=int, default=1)
    args = parser.parse_args(argv)
    report = convert(args.root, args.out, tuple(args.areas), args.workers)
    for area, n in report["converted"].items():
        print(f"Area_{area}: {n} rooms -> {os.path.join(args.out, f's3dis_infos_Area_{area}.pkl')}")
    for room in report["no_walls"]:
        print(f"dropped room without walls: {room}", file=sys.stderr)
    for room, reason in report["broken"]:
        print(f"skipped broken room {room}: {reason}", file=sys.stderr)
    return 0 if sum(report["converted"].values()) else 1


if __name__ == "__main__":
    sys.exit(main())

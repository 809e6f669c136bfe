"""ScanNet v2 (+ SceneCAD layout): reader of the mmdet3d/TUN3D preprocessed tree and a converter
from raw scans.

Preprocessed tree (what `convert` writes and `ScanNetDataset` reads)::

    <root>/points/<scene>.bin          float32 [N,6] x y z r g b (rgb 0-255), UNALIGNED raw frame
    <root>/instance_mask/<scene>.bin   int64 [N], 0 = unannotated, objects from 1
    <root>/semantic_mask/<scene>.bin   int64 [N], raw nyu40 ids (0 = unannotated)
    <root>/super_points/<scene>.bin    int64 [N], mesh segment ids (segIndices; optional)
    <root>/posed_images/<scene>/       (optional) <i>.jpg, <i>.png depth mm, <i>.txt cam2world
                                       (raw frame), intrinsic.txt
    <root>/<prefix>_infos_<split>.pkl  mmdet3d v1.1: {"metainfo": {...}, "data_list": [item, ...]}

item: ``lidar_points.lidar_path``, ``pts_instance_mask_path``, ``pts_semantic_mask_path``,
``super_pts_path`` (optional),
``axis_align_matrix`` (4x4, p' = M [p, 1]), ``instances`` [{bbox_3d: (cx,cy,cz,dx,dy,dz) in the
ALIGNED frame, bbox_label_3d: 0..17}], and TUN3D's ``layout_verts`` (walls, 4x[x,y,z], aligned,
sorted by z), ``horizontal_quads`` and ``n_quads_eval``.

CLI: ``python -m tun3d.data.scannet convert --scans DIR --planes DIR --out DIR
[--label-map TSV] [--split-dir DIR] [--workers N]``.
"""
from __future__ import annotations

import argparse
import csv
import json
import os
import pickle
import sys

import numpy as np

from .dataset import CorruptSceneError, SceneDataset, make_scene, read_bin

__all__ = ["CLASSES", "NYU40_IDS", "nyu40_to_class", "align_points", "ScanNetDataset",
           "read_label_map", "read_axis_alignment", "read_mesh_vertices", "scenecad_layout",
           "convert_scene", "convert", "main"]

CLASSES = ("cabinet", "bed", "chair", "sofa", "table", "door", "window", "bookshelf", "picture",
           "counter", "desk", "curtain", "refrigerator", "showercurtrain", "toilet", "sink",
           "bathtub", "garbagebin")
NYU40_IDS = (3, 4, 5, 6, 7, 8, 9, 10, 11, 12, 14, 16, 24, 28, 33, 34, 36, 39)

_NYU40_LUT = np.full(41, len(CLASSES), dtype=np.int64)
_NYU40_LUT[list(NYU40_IDS)] = np.arange(len(CLASSES))


def nyu40_to_class(nyu40):
    """Raw nyu40 ids [N] -> ScanNet-18 class index int64 [N] (18 = not one of the classes)."""
    nyu40 = np.asarray(nyu40, dtype=np.int64)
    out = np.full(nyu40.shape, len(CLASSES), dtype=np.int64)
    ok = (nyu40 >= 0) & (nyu40 <= 40)
    out[ok] = _NYU40_LUT[nyu40[ok]]
    return out


def align_points(xyz, matrix):
    """xyz [N,3] -> matrix [4,4] applied as p' = M [p, 1] -> float64 [N,3]."""
    matrix = np.asarray(matrix, dtype=np.float64)
    if matrix.shape != (4, 4):
        raise ValueError(f"axis_align_matrix must be 4x4, got {matrix.shape}")
    xyz = np.asarray(xyz, dtype=np.float64)
    return xyz @ matrix[:3, :3].T + matrix[:3, 3]


def _find_info(data_root, prefix, split, info_file):
    if not os.path.isdir(data_root):
        raise FileNotFoundError(f"data root {data_root!r} does not exist (expected a ScanNet-layout "
                                f"tree with points/ and {prefix}_infos_<split>.pkl)")
    if info_file is not None:
        path = info_file if os.path.isabs(info_file) else os.path.join(data_root, info_file)
        if not os.path.isfile(path):
            raise FileNotFoundError(f"info file {path!r} not found")
        return path
    tried = [f"{prefix}_layout_infos_{split}.pkl", f"{prefix}_infos_{split}.pkl"]
    for name in tried:
        if os.path.isfile(os.path.join(data_root, name)):
            return os.path.join(data_root, name)
    raise FileNotFoundError(f"no info file for split {split!r} in {data_root!r}: expected one of "
                            f"{tried} (or pass info_file=...)")


class ScanNetDataset(SceneDataset):
    """Scenes of a ScanNet-layout tree (ScanNet, or the synthetic writer's trees with
    prefix='synthetic'), brought to the aligned frame (floor at z = 0).

    Scene dict as `tun3d.data.dataset.make_scene`, plus ``instance_mask`` (int64 [N], 0 =
    unannotated), ``semantic_mask`` (class index into ``classes``, ``len(classes)`` = other) and
    ``superpoints`` (int64 [N]) when their files exist, ``frames_dir`` (the scene's posed_images
    folder) when it exists, and ``axis_align_matrix`` float64 [4,4] (aligned = M @ raw, so a
    raw-frame pose maps to the scene as M @ cam2world).
    """

    def __init__(self, data_root, split="train", prefix="scannet", info_file=None, transform=None,
                 seed=0):
        super().__init__(transform, seed)
        self.data_root = data_root
        self.dataset = prefix
        self.info_path = _find_info(data_root, prefix, split, info_file)
        try:
            with open(self.info_path, "rb") as f:
                infos = pickle.load(f)
            self.items = list(infos["data_list"])
        except (pickle.UnpicklingError, EOFError, KeyError, TypeError) as err:
            raise CorruptSceneError(f"info file {self.info_path!r} is not an mmdet3d v1.1 info "
                                    f"pickle with a 'data_list': {err!r}") from err
        categories = (infos.get("metainfo") or {}).get("categories")
        self.classes = (tuple(sorted(categories, key=categories.get)) if categories else CLASSES)
        self.names = [os.path.splitext(os.path.basename(it["lidar_points"]["lidar_path"]))[0]
                      for it in self.items]

    def _path(self, folder, rel):
        """v1.1 paths are file names inside `folder`; older infos hold paths relative to the root."""
        if "/" in rel or os.sep in rel:
            return os.path.join(self.data_root, rel)
        return os.path.join(self.data_root, folder, rel)

    def load(self, index):
        item, name = self.items[index], self.names[index]
        raw = read_bin(self._path("points", item["lidar_points"]["lidar_path"]), np.float32, 6, name)
        matrix = np.asarray(item.get("axis_align_matrix", np.eye(4)), dtype=np.float64)
        points = raw  # a fresh array
        if not np.array_equal(matrix, np.eye(4)):
            points[:, :3] = align_points(raw[:, :3], matrix)
        instances = item.get("instances", [])
        extra = {"axis_align_matrix": matrix}
        for key, folder, field in (("instance_mask", "instance_mask", "pts_instance_mask_path"),
                                   ("semantic_mask", "semantic_mask", "pts_semantic_mask_path"),
                                   ("superpoints", "super_points", "super_pts_path")):
            rel = item.get(field)
            if rel is not None and os.path.isfile(self._path(folder, rel)):
                extra[key] = read_bin(self._path(folder, rel), np.int64, None, name)
        if "semantic_mask" in extra:
            extra["semantic_mask"] = nyu40_to_class(extra["semantic_mask"])
        frames = os.path.join(self.data_root, "posed_images", name)
        if os.path.isdir(frames):
            extra["frames_dir"] = frames
        return make_scene(
            name, points,
            boxes=[inst["bbox_3d"] for inst in instances],
            labels=[inst["bbox_label_3d"] for inst in instances],
            walls=item.get("layout_verts"), horizontal=item.get("horizontal_quads"),
            n_quads_eval=item.get("n_quads_eval", 0), classes=self.classes, dataset=self.dataset,
            **extra)


# ----------------------------------------------------------------------------- raw -> preprocessed

def read_label_map(tsv_path):
    """scannetv2-labels.combined.tsv -> {raw_category: nyu40 id}."""
    with open(tsv_path, newline="") as f:
        rows = list(csv.DictReader(f, delimiter="\t"))
    if not rows or "raw_category" not in rows[0] or "nyu40id" not in rows[0]:
        raise ValueError(f"{tsv_path}: expected a tab-separated file with columns raw_category, nyu40id")
    return {r["raw_category"]: int(r["nyu40id"]) for r in rows if r["nyu40id"].strip()}


def read_axis_alignment(meta_path):
    """<scene>.txt -> axisAlignment as float64 [4,4] (row-major); identity when absent (test scans)."""
    with open(meta_path) as f:
        for line in f:
            key, _, value = line.partition("=")
            if key.strip() == "axisAlignment":
                values = [float(v) for v in value.split()]
                if len(values) != 16:
                    raise ValueError(f"{meta_path}: axisAlignment has {len(values)} values, not 16")
                return np.array(values, dtype=np.float64).reshape(4, 4)
    return np.eye(4)


def read_mesh_vertices(ply_path):
    """<scene>_vh_clean_2.ply -> float32 [V,6] x y z r g b (rgb 0-255), vertex order kept."""
    import trimesh

    mesh = trimesh.load(ply_path, process=False, force="mesh")
    xyz = np.asarray(mesh.vertices, dtype=np.float32)
    colors = getattr(mesh.visual, "vertex_colors", None)
    if colors is None or len(colors) != len(xyz):
        raise ValueError(f"{ply_path}: no per-vertex colours")
    return np.concatenate([xyz, np.asarray(colors[:, :3], dtype=np.float32)], axis=1)


def _plane_normal(pts):
    """Unit normal [3] of the least-squares plane through pts [K,3]."""
    centred = pts - pts.mean(axis=0)
    return np.linalg.svd(centred, full_matrices=False)[2][-1]


def _approximate_polygon(pts):
    """Vertical polygon [K>4,3] -> 4 vertices: split at mid-height; in each half keep the two
    extreme vertices along the polygon's dominant horizontal axis (x or y). None if degenerate."""
    mid = 0.5 * (pts[:, 2].min() + pts[:, 2].max())
    axis = int(np.argmax(np.ptp(pts[:, :2], axis=0)))
    out = []
    for half in (pts[pts[:, 2] <= mid], pts[pts[:, 2] > mid]):
        if len(half) < 2:
            return None
        out += [half[half[:, axis].argmin()], half[half[:, axis].argmax()]]
    return np.stack(out)


def scenecad_layout(planes_json, axis_align, approximate_non_quads=False):
    """SceneCAD ``scannet_planes/<scene>.json`` -> (walls [W,4,3], horizontal [H,4,3], n_quads_eval).

    Verts are raw ScanNet Y-up: (x, y, z) -> (x, -z, y), then the axis alignment. Polygons with a
    least-squares normal |n_z| < 0.2 are walls, |n_z| > 0.8 floor/ceiling; 4-vertex polygons are
    kept, larger wall polygons only with approximate_non_quads (TUN3D's train rule). Vertices of
    every quad sorted by z. n_quads_eval = number of polygons in the file (the F1 denominator).
    """
    with open(planes_json) as f:
        data = json.load(f)
    verts = np.asarray(data["verts"], dtype=np.float64).reshape(-1, 3)
    zup = np.stack([verts[:, 0], -verts[:, 2], verts[:, 1]], axis=1)
    verts = align_points(zup, axis_align)
    walls, horizontal = [], []
    for poly in data["quads"]:
        idx = np.asarray(poly, dtype=np.int64)
        if idx.min(initial=0) < 0 or idx.max(initial=0) >= len(verts):
            raise ValueError(f"{planes_json}: polygon index out of range ({len(verts)} verts)")
        if len(idx) < 4:
            continue
        pts = verts[idx]
        nz = abs(_plane_normal(pts)[2])
        if nz < 0.2:
            quad = pts if len(pts) == 4 else (_approximate_polygon(pts) if approximate_non_quads else None)
            if quad is not None:
                walls.append(quad[np.argsort(quad[:, 2], kind="stable")])
        elif nz > 0.8 and len(pts) == 4:
            horizontal.append(pts[np.argsort(pts[:, 2], kind="stable")])
    as_quads = lambda q: np.asarray(q, dtype=np.float32).reshape(-1, 4, 3)  # noqa: E731
    return as_quads(walls), as_quads(horizontal), len(data["quads"])


def convert_scene(scene, scans_dir, planes_dir, label_map, approximate_non_quads=False):
    """One raw scan -> (points float32 [V,6] unaligned, {folder: int64 [V]} for instance_mask,
    semantic_mask (nyu40) and super_points (segIndices), info item). Scans without an
    aggregation (test) get zero masks and no boxes; scans without a SceneCAD json get an empty
    layout."""
    base = os.path.join(scans_dir, scene)
    points = read_mesh_vertices(os.path.join(base, f"{scene}_vh_clean_2.ply"))
    matrix = read_axis_alignment(os.path.join(base, f"{scene}.txt"))
    instance = np.zeros(len(points), dtype=np.int64)
    semantic = np.zeros(len(points), dtype=np.int64)
    with open(os.path.join(base, f"{scene}_vh_clean_2.0.010000.segs.json")) as f:
        seg_of_vertex = np.asarray(json.load(f)["segIndices"], dtype=np.int64)
    if len(seg_of_vertex) != len(points):
        raise ValueError(f"segIndices has {len(seg_of_vertex)} entries for {len(points)} vertices")
    agg_path = os.path.join(base, f"{scene}.aggregation.json")
    if os.path.isfile(agg_path):
        with open(agg_path) as f:
            groups = json.load(f)["segGroups"]
        for group in groups:
            member = np.isin(seg_of_vertex, np.asarray(group["segments"], dtype=np.int64))
            instance[member] = int(group["objectId"]) + 1
            semantic[member] = label_map.get(group["label"], 0)
    aligned = align_points(points[:, :3], matrix)
    instances = []
    for obj in np.unique(instance[instance > 0]):
        member = instance == obj
        cls = int(nyu40_to_class(semantic[member][:1])[0])
        if cls == len(CLASSES):
            continue
        lo, hi = aligned[member].min(axis=0), aligned[member].max(axis=0)
        instances.append({"bbox_3d": [*((lo + hi) / 2), *(hi - lo)], "bbox_label_3d": cls})
    planes_path = os.path.join(planes_dir, f"{scene}.json")
    if os.path.isfile(planes_path):
        walls, horizontal, n_quads = scenecad_layout(planes_path, matrix, approximate_non_quads)
    else:
        walls, horizontal, n_quads = np.zeros((0, 4, 3)), np.zeros((0, 4, 3)), 0
    info = {
        "lidar_points": {"num_pts_feats": 6, "lidar_path": f"{scene}.bin"},
        "pts_instance_mask_path": f"{scene}.bin", "pts_semantic_mask_path": f"{scene}.bin",
        "super_pts_path": f"{scene}.bin", "axis_align_matrix": matrix.tolist(), "instances": instances,
        "layout_verts": walls.tolist(), "horizontal_quads": horizontal.tolist(),
        "n_quads_eval": int(n_quads),
    }
    masks = {"instance_mask": instance, "semantic_mask": semantic, "super_points": seg_of_vertex}
    return points, masks, info


def _read_split_lists(split_dir):
    splits = {}
    for split in ("train", "val", "test"):
        path = os.path.join(split_dir, f"scannetv2_{split}.txt")
        if os.path.isfile(path):
            with open(path) as f:
                splits[split] = [line.strip() for line in f if line.strip()]
    if not splits:
        raise FileNotFoundError(f"no split list in {split_dir!r}: expected scannetv2_train.txt, "
                                f"scannetv2_val.txt and/or scannetv2_test.txt")
    return splits


def _convert_one(args):
    scene, scans, planes, label_map, approximate, out = args
    try:
        points, masks, info = convert_scene(scene, scans, planes, label_map, approximate)
    except Exception as err:  # reported and skipped: one broken scan must not stop the conversion
        return scene, None, f"{type(err).__name__}: {err}"
    for folder, arr in (("points", points), *masks.items()):
        arr.tofile(os.path.join(out, folder, f"{scene}.bin"))
    return scene, info, None


def convert(scans, planes, out, label_map, split_dir=None, workers=1, progress=True):
    """Convert every scan folder under `scans` (ScanNet ``scans/``) into the preprocessed tree at
    `out`, one ``scannet_infos_<split>.pkl`` per split (split lists from `split_dir`, else a single
    split 'all'; non-quad SceneCAD walls are approximated for 'train' only). Broken scans are
    skipped. Returns {"converted": {split: n}, "broken": [(scene, reason)]}."""
    from tqdm import tqdm

    if not os.path.isdir(scans):
        raise FileNotFoundError(f"scans directory {scans!r} does not exist (expected ScanNet "
                                f"scans/<scene>/<scene>_vh_clean_2.ply ...)")
    if not os.path.isdir(planes):
        raise FileNotFoundError(f"planes directory {planes!r} does not exist (expected SceneCAD "
                                f"scannet_planes/<scene>.json)")
    labels = read_label_map(label_map)
    available = sorted(d for d in os.listdir(scans) if os.path.isdir(os.path.join(scans, d)))
    if split_dir is None:
        splits = {"all": available}
    else:
        present = set(available)
        splits = {k: [s for s in v if s in present] for k, v in _read_split_lists(split_dir).items()}
    for folder in ("points", "instance_mask", "semantic_mask", "super_points"):
        os.makedirs(os.path.join(out, folder), exist_ok=True)
    jobs = [(s, scans, planes, labels, split == "train", out) for split, names in splits.items()
            for s in names]
    if workers > 1:
        from multiprocessing import Pool
        with Pool(workers) as pool:
            outcomes = list(tqdm(pool.imap_unordered(_convert_one, jobs), total=len(jobs),
                                 disable=not progress, desc="scannet"))
    else:
        outcomes = [_convert_one(job) for job in tqdm(jobs, disable=not progress, desc="scannet")]
    results = {scene: info for scene, info, _ in outcomes}
    broken = [(scene, error) for scene, _, error in outcomes if error is not None]
    converted = {}
    categories = {name: i for i, name in enumerate(CLASSES)}
    for split, names in splits.items():
        data_list = [results[s] for s in names if results.get(s) is not None]
        converted[split] = len(data_list)
        with open(os.path.join(out, f"scannet_infos_{split}.pkl"), "wb") as f:
            pickle.dump({"metainfo": {"categories": categories, "dataset": "scannet",
                                      "info_version": "1.1"}, "data_list": data_list}, f)
    return {"converted": converted, "broken": sorted(broken)}


def _default_label_map(scans):
    for folder in (scans, os.path.dirname(os.path.abspath(scans))):
        for sub in ("", "meta_data"):
            path = os.path.join(folder, sub, "scannetv2-labels.combined.tsv")
            if os.path.isfile(path):
                return path
    return None


def main(argv=None):
    parser = argparse.ArgumentParser(prog="python -m tun3d.data.scannet",
                                     description="ScanNet v2 + SceneCAD tools.")
    sub = parser.add_subparsers(dest="command", required=True)
    conv = sub.add_parser("convert", help="raw scans + SceneCAD planes -> preprocessed tree")
    conv.add_argument("--scans", required=True, help="ScanNet scans/ folder (one folder per scene)")
    conv.add_argument("--planes", required=True, help="SceneCAD scannet_planes/ folder (<scene>.json)")
    conv.add_argument("--out", required=True, help="output folder (points/, masks, infos pkl)")
    conv.add_argument("--label-map", help="scannetv2-labels.combined.tsv (default: looked up next "
                                          "to --scans)")
    conv.add_argument("--split-dir", help="folder with scannetv2_{train,val,test}.txt (default: "
                                          "one split 'all')")
    conv.add_argument("--workers", type=int, default=1)
    args = parser.parse_args(argv)
    label_map = args.label_map or _default_label_map(args.scans)
    if label_map is None or not os.path.isfile(label_map):
        parser.error("scannetv2-labels.combined.tsv not found next to --scans; pass --label-map")
    report = convert(args.scans, args.planes, args.out, label_map, args.split_dir, args.workers)
    for split, n in report["converted"].items():
        print(f"{split}: {n} scenes -> {os.path.join(args.out, f'scannet_infos_{split}.pkl')}")
    for scene, reason in report["broken"]:
        print(f"skipped broken scene {scene}: {reason}", file=sys.stderr)
    return 0 if sum(report["converted"].values()) else 1


if __name__ == "__main__":
    sys.exit(main())

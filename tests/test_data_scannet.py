"""ScanNet reader (real mmdet3d samples) and raw-scan converter (a tiny scan built here)."""
import json
import os
import pickle

import numpy as np
import pytest
import trimesh

from tun3d.data.dataset import CorruptSceneError, build_dataset
from tun3d.data.scannet import CLASSES, NYU40_IDS, ScanNetDataset, main, nyu40_to_class


def _homogeneous(xyz, matrix):
    return (np.c_[xyz, np.ones(len(xyz))] @ np.asarray(matrix).T)[:, :3]


def _inside(xyz, box, eps=1e-4):
    return np.all(np.abs(xyz - box[:3]) <= box[3:] / 2 + eps, axis=1)


def _same_vertices(quad, expected, atol=1e-5):
    """quad [4,3] holds the same 4 vertices as expected [4,3], in any order."""
    d = np.linalg.norm(quad[:, None] - expected[None], axis=2)
    return bool(np.all(d.min(axis=1) < atol) and np.all(d.min(axis=0) < atol))


def _right_of_walk(walls, centroid):
    d = walls[:, 1, :2] - walls[:, 0, :2]
    c = centroid[None, :2] - walls[:, 0, :2]
    return d[:, 0] * c[:, 1] - d[:, 1] * c[:, 0] <= 1e-9


# ------------------------------------------------------------------ real samples (../shared/data)

def test_reader_applies_axis_alignment(shared_data):
    root = os.path.join(shared_data, "mmdet3d/tests/data/scannet")
    scene = ScanNetDataset(root, "train", info_file="scannet_infos.pkl")[0]
    with open(os.path.join(root, "scannet_infos.pkl"), "rb") as f:
        info = pickle.load(f)["data_list"][0]
    raw = np.fromfile(os.path.join(root, "points/scene0000_00.bin"), dtype=np.float32).reshape(-1, 6)
    np.testing.assert_allclose(scene["points"][:, :3], _homogeneous(raw[:, :3], info["axis_align_matrix"]),
                               atol=1e-5)
    np.testing.assert_array_equal(scene["points"][:, 3:], raw[:, 3:])
    np.testing.assert_allclose(scene["boxes"], [i["bbox_3d"] for i in info["instances"]], atol=1e-6)
    assert scene["labels"].tolist() == [i["bbox_label_3d"] for i in info["instances"]]
    assert scene["classes"] == CLASSES and scene["name"] == "scene0000_00"
    assert scene["walls"].shape == (0, 4, 3) and scene["n_quads_eval"] == 0


def test_real_sample_boxes_contain_their_instances(shared_data, tmp_path):
    """mmdet3d's 100-point fixture stores its points already aligned (unlike real trees), so its
    info is re-written with the identity matrix; every instance of a ScanNet-18 class then lies in
    a box of its class."""
    root = os.path.join(shared_data, "mmdet3d/tests/data/scannet")
    with open(os.path.join(root, "scannet_infos.pkl"), "rb") as f:
        infos = pickle.load(f)
    infos["data_list"][0]["axis_align_matrix"] = np.eye(4).tolist()
    with open(tmp_path / "infos.pkl", "wb") as f:
        pickle.dump(infos, f)
    scene = ScanNetDataset(root, "val", info_file=str(tmp_path / "infos.pkl"))[0]
    sem_raw = np.fromfile(os.path.join(root, "semantic_mask/scene0000_00.bin"), dtype=np.int64)
    assert scene["semantic_mask"].tolist() == [NYU40_IDS.index(v) if v in NYU40_IDS else 18 for v in sem_raw]
    ins, sem, xyz = scene["instance_mask"], scene["semantic_mask"], scene["points"][:, :3]
    checked = 0
    for k in np.unique(ins[ins > 0]):
        cls = sem[ins == k][0]
        if cls == len(CLASSES):
            continue
        same = [b for b, lab in zip(scene["boxes"], scene["labels"]) if lab == cls]
        assert any(_inside(xyz[ins == k], b).all() for b in same), f"instance {k} (class {CLASSES[cls]})"
        checked += 1
    assert checked >= 15


def test_demo_scene_alignment_puts_floor_at_zero(shared_data, tmp_path):
    """The real 40k-point scene0000_00 (raw frame) with the real matrix: floor near z = 0 and the
    aligned boxes enclose most points (they do not in the raw frame)."""
    (tmp_path / "points").mkdir()
    os.symlink(os.path.join(shared_data, "mmdet3d/demo/data/scannet/scene0000_00.bin"),
               tmp_path / "points/scene0000_00.bin")
    with open(os.path.join(shared_data, "mmdet3d/tests/data/scannet/scannet_infos.pkl"), "rb") as f:
        infos = pickle.load(f)
    with open(tmp_path / "scannet_infos_val.pkl", "wb") as f:
        pickle.dump(infos, f)
    scene = build_dataset("scannet", str(tmp_path), "val", augment=False)[0]
    z = scene["points"][:, 2]
    assert abs(np.percentile(z, 2)) < 0.05 and z.min() > -0.15
    assert 2.5 < np.percentile(z, 99.5) < 3.2
    raw = np.fromfile(tmp_path / "points/scene0000_00.bin", dtype=np.float32).reshape(-1, 6)
    aligned = scene["points"][:, :3]
    np.testing.assert_array_equal(scene["points"][:, 3:], raw[:, 3:])  # colours stay 0-255
    in_aligned = np.any([_inside(aligned, b, 0) for b in scene["boxes"]], axis=0).mean()
    in_raw = np.any([_inside(raw[:, :3], b, 0) for b in scene["boxes"]], axis=0).mean()
    assert in_aligned > 0.5 and in_raw < 0.1


def test_reader_errors(tmp_path):
    with pytest.raises(FileNotFoundError, match="does not exist"):
        ScanNetDataset(str(tmp_path / "nope"), "train")
    with pytest.raises(FileNotFoundError, match="scannet_infos_train.pkl"):
        ScanNetDataset(str(tmp_path), "train")
    (tmp_path / "points").mkdir()
    np.zeros(7, dtype=np.float32).tofile(tmp_path / "points/sceneX.bin")
    with open(tmp_path / "scannet_infos_train.pkl", "wb") as f:
        pickle.dump({"data_list": [{"lidar_points": {"lidar_path": "sceneX.bin"}}]}, f)
    with pytest.raises(CorruptSceneError, match="sceneX"):
        ScanNetDataset(str(tmp_path), "train")[0]
    (tmp_path / "scannet_infos_val.pkl").write_bytes(b"not a pickle")
    with pytest.raises(CorruptSceneError, match="scannet_infos_val.pkl"):
        ScanNetDataset(str(tmp_path), "val")


def test_nyu40_mapping():
    ids = np.array([0, 1, 3, 39, 40, 24, -1, 99])
    assert nyu40_to_class(ids).tolist() == [18, 18, 0, 17, 18, 12, 18, 18]


# ------------------------------------------------------------------ converter on a hand-built scan

_MATRIX = np.array([[np.cos(0.5), -np.sin(0.5), 0, 1.5],
                    [np.sin(0.5), np.cos(0.5), 0, -2.0],
                    [0, 0, 1, -0.1],
                    [0, 0, 0, 1]])


def _box_vertices(rng, lo, hi, n):
    return rng.uniform(lo, hi, size=(n, 3))


def _write_scan(root, scene, rng, with_agg=True, matrix=_MATRIX):
    """A scan folder: mesh vertices of a chair (segs 0,1), a table (seg 2), a lamp (unknown label,
    seg 3) and a wall (seg 4); returns the raw vertices and per-vertex object ids (0 = none)."""
    d = root / "scans" / scene
    d.mkdir(parents=True)
    parts = [((0.0, 0.0, 0.0), (0.5, 0.6, 0.9), 30), ((0.1, 0.1, 0.4), (0.4, 0.5, 0.5), 20),
             ((1.0, 1.0, 0.0), (2.0, 1.8, 0.75), 40), ((2.5, 0.0, 0.0), (2.7, 0.2, 1.5), 10),
             ((-1.0, -1.0, 0.0), (3.0, -0.98, 2.5), 50), ((0.0, 2.5, 0.0), (0.5, 3.0, 0.1), 15)]
    verts, segs = [], []
    for seg, (lo, hi, n) in enumerate(parts):
        verts.append(_box_vertices(rng, lo, hi, n))
        segs += [seg] * n
    verts = np.concatenate(verts)
    colors = np.c_[rng.integers(0, 256, size=(len(verts), 3)), np.full(len(verts), 255)].astype(np.uint8)
    faces = np.arange(len(verts) - len(verts) % 3).reshape(-1, 3)
    mesh = trimesh.Trimesh(verts, faces, vertex_colors=colors, process=False)
    mesh.export(d / f"{scene}_vh_clean_2.ply")
    with open(d / f"{scene}_vh_clean_2.0.010000.segs.json", "w") as f:
        json.dump({"params": {}, "sceneId": scene, "segIndices": segs}, f)
    groups = [{"id": 0, "objectId": 0, "segments": [0, 1], "label": "chair"},
              {"id": 1, "objectId": 1, "segments": [2], "label": "table"},
              {"id": 2, "objectId": 2, "segments": [3], "label": "lamp"},
              {"id": 3, "objectId": 3, "segments": [4], "label": "wall"}]
    if with_agg:
        with open(d / f"{scene}.aggregation.json", "w") as f:
            json.dump({"sceneId": scene, "segGroups": groups}, f)
    with open(d / f"{scene}.txt", "w") as f:
        f.write("colorWidth = 1296\n")
        f.write("axisAlignment = " + " ".join(f"{v:.9f}" for v in matrix.reshape(-1)) + "\n")
    obj = np.zeros(len(verts), dtype=np.int64)
    seg_arr = np.array(segs)
    for g in groups:
        obj[np.isin(seg_arr, g["segments"])] = g["objectId"] + 1
    return verts, colors, obj, np.array(segs)


# SceneCAD polygons, z-up coordinates before the Y-up storage swap
_WALL4 = np.array([[-1, -1, 0], [3, -1, 0], [-1, -1, 2.5], [3, -1, 2.5]], dtype=float)
_WALL6 = np.array([[3, -1, 0], [3, 1, 0], [3, 3, 0], [3, -1, 2.5], [3, 1, 2.6], [3, 3, 2.5]], dtype=float)
_FLOOR = np.array([[-1, -1, 0], [3, -1, 0], [3, 3, 0], [-1, 3, 0]], dtype=float)
_TRI = np.array([[-1, 3, 0], [-1, -1, 0], [-1, 3, 2.5]], dtype=float)


def _write_planes(root, scene):
    polys = [_WALL4, _WALL6, _FLOOR, _TRI]
    zup = np.concatenate(polys)
    yup = np.stack([zup[:, 0], zup[:, 2], -zup[:, 1]], axis=1)  # stored as (x, z, -y)
    idx, start = [], 0
    for p in polys:
        idx.append(list(range(start, start + len(p))))
        start += len(p)
    (root / "planes").mkdir(exist_ok=True)
    with open(root / "planes" / f"{scene}.json", "w") as f:
        json.dump({"verts": yup.tolist(), "quads": idx}, f)


def _write_meta(root):
    (root / "meta").mkdir()
    rows = ["index\traw_category\tcategory\tcount\tnyu40id\tnyu40class",
            "1\tchair\tchair\t1\t5\tchair", "2\ttable\ttable\t1\t7\ttable",
            "3\twall\twall\t1\t1\twall", "4\tlamp\tlamp\t1\t35\tlamp"]
    (root / "meta" / "scannetv2-labels.combined.tsv").write_text("\n".join(rows) + "\n")
    (root / "meta" / "scannetv2_train.txt").write_text("scene0000_00\n")
    (root / "meta" / "scannetv2_val.txt").write_text("scene0001_00\nscene0002_00\n")
    (root / "meta" / "scannetv2_test.txt").write_text("scene0707_00\n")


@pytest.fixture
def raw_tree(tmp_path):
    rng = np.random.default_rng(0)
    scans = {s: _write_scan(tmp_path, s, rng) for s in ("scene0000_00", "scene0001_00")}
    scans["scene0707_00"] = _write_scan(tmp_path, "scene0707_00", rng, with_agg=False, matrix=np.eye(4))
    for s in ("scene0000_00", "scene0001_00"):
        _write_planes(tmp_path, s)
    broken = tmp_path / "scans" / "scene0002_00"  # listed in val, mesh file corrupt
    broken.mkdir()
    (broken / "scene0002_00_vh_clean_2.ply").write_bytes(b"ply\nformat garbage\n")
    _write_meta(tmp_path)
    return tmp_path, scans


def test_converter_cli_round_trip(raw_tree, capsys):
    root, scans = raw_tree
    rc = main(["convert", "--scans", str(root / "scans"), "--planes", str(root / "planes"),
               "--out", str(root / "out"), "--label-map", str(root / "meta/scannetv2-labels.combined.tsv"),
               "--split-dir", str(root / "meta")])
    assert rc == 0
    (root / "out" / "posed_images" / "scene0000_00").mkdir(parents=True)
    err = capsys.readouterr().err
    assert "scene0002_00" in err and "broken" in err
    train = ScanNetDataset(str(root / "out"), "train")
    val = ScanNetDataset(str(root / "out"), "val")
    test = ScanNetDataset(str(root / "out"), "test")
    assert train.names == ["scene0000_00"] and val.names == ["scene0001_00"]
    assert test.names == ["scene0707_00"]

    assert train[0]["frames_dir"] == str(root / "out" / "posed_images" / "scene0000_00")
    assert "frames_dir" not in val[0]
    for ds, approx in ((train, True), (val, False)):
        scene = ds[0]
        verts, colors, obj, segs = scans[scene["name"]]
        assert scene["superpoints"].tolist() == segs.tolist()
        aligned = _homogeneous(verts, _MATRIX)
        np.testing.assert_allclose(scene["points"][:, :3], aligned, atol=1e-5)
        np.testing.assert_array_equal(scene["points"][:, 3:], colors[:, :3])
        assert scene["instance_mask"].tolist() == obj.tolist()
        # chair (object 1) -> class 2, table (object 2) -> class 4; lamp and wall are not classes
        assert scene["labels"].tolist() == [CLASSES.index("chair"), CLASSES.index("table")]
        for box, k in zip(scene["boxes"], (1, 2)):
            lo, hi = aligned[obj == k].min(0), aligned[obj == k].max(0)
            np.testing.assert_allclose(box, np.r_[(lo + hi) / 2, hi - lo], atol=1e-5)
        expected_sem = np.where(obj == 1, 2, np.where(obj == 2, 4, 18))
        assert scene["semantic_mask"].tolist() == expected_sem.tolist()
        # layout: the 4-vertex wall always, the 6-vertex wall only approximated on train
        assert scene["n_quads_eval"] == 4
        assert len(scene["walls"]) == (2 if approx else 1)
        assert len(scene["horizontal"]) == 1
        assert _same_vertices(scene["horizontal"][0], _homogeneous(_FLOOR, _MATRIX))
        wall4 = _homogeneous(_WALL4, _MATRIX)
        matches = [_same_vertices(w, wall4) for w in scene["walls"]]
        assert sum(matches) == 1
        assert _right_of_walk(scene["walls"], scene["points"][:, :2].mean(0)).all()
        if approx:  # extreme points along the wall at the bottom and the top halves
            ends = _homogeneous(np.array([[3, -1, 0], [3, 3, 0], [3, -1, 2.5], [3, 3, 2.5]]), _MATRIX)
            assert _same_vertices(scene["walls"][matches.index(False)], ends)

    scene = test[0]
    assert len(scene["boxes"]) == 0 and scene["instance_mask"].max() == 0
    assert scene["walls"].shape == (0, 4, 3) and scene["n_quads_eval"] == 0
    np.testing.assert_allclose(scene["points"][:, :3], scans["scene0707_00"][0], atol=1e-6)


def test_converter_errors(tmp_path):
    with pytest.raises(SystemExit):
        main(["convert", "--scans", str(tmp_path), "--planes", str(tmp_path), "--out", str(tmp_path / "o")])
    (tmp_path / "labels.tsv").write_text("raw_category\tnyu40id\nchair\t5\n")
    with pytest.raises(FileNotFoundError, match="scans directory"):
        main(["convert", "--scans", str(tmp_path / "missing"), "--planes", str(tmp_path),
              "--out", str(tmp_path / "o"), "--label-map", str(tmp_path / "labels.tsv")])
    with pytest.raises(FileNotFoundError, match="scannetv2_train.txt"):
        main(["convert", "--scans", str(tmp_path), "--planes", str(tmp_path), "--out", str(tmp_path / "o"),
              "--label-map", str(tmp_path / "labels.tsv"), "--split-dir", str(tmp_path)])


def test_reads_synthetic_writer_tree(tmp_path):
    """Round trip through the synthetic helper's ScanNet-layout writer (prefix 'synthetic')."""
    from tun3d.data.synthetic import generate_scene
    from tun3d.data.synthetic.writer import write_scannet_tree

    scenes = [generate_scene(3, max_points=5000, n_views=6)]
    write_scannet_tree(scenes, str(tmp_path), split="val")
    ds = build_dataset("synthetic", str(tmp_path), "val", augment=False)
    assert ds.names == [s["name"] for s in scenes] and ds.classes == CLASSES
    for src, i in zip(scenes, range(len(ds))):
        got = ds.load(i)
        np.testing.assert_array_equal(got["points"], src["points"])
        np.testing.assert_allclose(got["boxes"], src["boxes"], atol=1e-6)
        assert got["labels"].tolist() == src["labels"].tolist()
        assert got["n_quads_eval"] == src["n_quads_eval"]
        assert len(got["walls"]) == len(src["walls"])
        for w in src["walls"]:
            assert sum(_same_vertices(g, w) for g in got["walls"]) == 1
        assert _right_of_walk(got["walls"], got["points"][:, :2].mean(0)).all()
        np.testing.assert_allclose(got["horizontal"], src["horizontal"], atol=1e-6)
        # masks: writer stores box index + 1 and nyu40 ids; the reader gives ids and class indices
        assert (got["instance_mask"] - 1).tolist() == np.asarray(src["instance_mask"]).tolist()
        sem = np.asarray(src["semantic_mask"])
        assert got["semantic_mask"].tolist() == np.where(sem < 0, len(CLASSES), sem).tolist()
        for k, box in enumerate(got["boxes"]):  # each box holds its object's points, up to the
            # generator's position noise (std 3 mm clipped at 3 std)
            assert _inside(got["points"][got["instance_mask"] == k + 1, :3], box, 0.0095).all()


def test_converter_module_entry_point_with_workers(raw_tree):
    import subprocess
    import sys

    root, _ = raw_tree
    repo = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    run = subprocess.run([sys.executable, "-m", "tun3d.data.scannet", "convert", "--scans", str(root / "scans"),
                          "--planes", str(root / "planes"), "--out", str(root / "out2"),
                          "--label-map", str(root / "meta/scannetv2-labels.combined.tsv"), "--workers", "2"],
                         cwd=repo, capture_output=True, text=True, timeout=120)
    assert run.returncode == 0, run.stderr
    assert "all: 3 scenes" in run.stdout and "scene0002_00" in run.stderr
    assert ScanNetDataset(str(root / "out2"), "all").names == ["scene0000_00", "scene0001_00", "scene0707_00"]

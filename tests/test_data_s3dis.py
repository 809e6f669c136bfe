"""S3DIS converter (hand-built Stanford tree) and reader (real 100-point mmdet3d sample)."""
import os

import numpy as np
import pytest

from tun3d.data.dataset import CorruptSceneError, build_dataset
from tun3d.data.s3dis import CLASSES, S3DISDataset, main, read_instance_file


def _inside(xyz, box, eps=1e-5):
    return np.all(np.abs(xyz - box[:3]) <= box[3:] / 2 + eps, axis=1)


def test_real_sample_boxes_contain_their_instances(shared_data):
    root = os.path.join(shared_data, "mmdet3d/tests/data/s3dis")
    scene = S3DISDataset(root, info_file="s3dis_infos.pkl")[0]
    sem13 = np.fromfile(os.path.join(root, "semantic_mask/Area_1_office_2.bin"), dtype=np.int64)
    raw = np.fromfile(os.path.join(root, "points/Area_1_office_2.bin"), dtype=np.float32).reshape(-1, 6)
    np.testing.assert_array_equal(scene["points"], raw)
    expected = [{7: 0, 8: 1, 9: 2, 10: 3, 11: 4}.get(v, 5) for v in sem13]
    assert scene["semantic_mask"].tolist() == expected
    ins, xyz = scene["instance_mask"], scene["points"][:, :3]
    checked = 0
    for k in np.unique(ins):
        cls = scene["semantic_mask"][ins == k][0]
        if cls == len(CLASSES):
            continue
        same = [b for b, lab in zip(scene["boxes"], scene["labels"]) if lab == cls]
        assert any(_inside(xyz[ins == k], b).all() for b in same), f"instance {k}"
        checked += 1
    assert checked >= 5 and xyz.min() >= 0


def _write(path, rows, stray_at=None):
    text = "".join(f"{x:.4f} {y:.4f} {z:.4f} {int(r)} {int(g)} {int(b)}\n" for x, y, z, r, g, b in rows)
    data = text.encode()
    if stray_at is not None:  # a control byte instead of the space before the k-th row's colour
        i = data.index(b" ", data.index(b"\n") * stray_at)
        data = data[:i] + b"\x10" + data[i + 1:]
    path.write_bytes(data)


def _slab(rng, lo, hi, n):
    xyz = rng.uniform(lo, hi, size=(n, 3))
    return np.c_[xyz, rng.integers(0, 256, size=(n, 3))]


@pytest.fixture
def stanford(tmp_path):
    rng = np.random.default_rng(1)
    base = tmp_path / "Stanford3dDataset_v1.2_Aligned_Version"
    office = base / "Area_1" / "office_1" / "Annotations"
    office.mkdir(parents=True)
    offset = np.array([10.0, -3.0, 1.5, 0, 0, 0])  # raw frame; the converter shifts to min 0
    parts = {
        "wall_1": _slab(rng, (0, 0, 0), (4, 0.1, 3), 300),      # along x, thin in y
        "wall_2": _slab(rng, (3.9, 0, 0), (4, 3, 3), 300),      # along y, thin in x
        "floor_1": _slab(rng, (0, 0, 0), (4, 3, 0.02), 300),
        "ceiling_1": _slab(rng, (0, 0, 2.98), (4, 3, 3), 300),
        "chair_1": _slab(rng, (1, 1, 0.02), (1.5, 1.5, 0.9), 80),
        "table_1": _slab(rng, (2, 1, 0.02), (3, 2, 0.75), 80),
        "stairs_1": _slab(rng, (0.5, 2, 0.02), (1, 2.5, 1), 40),
    }
    for name, rows in parts.items():
        _write(office / f"{name}.txt", rows + offset, stray_at=7 if name == "ceiling_1" else None)
    storage = base / "Area_1" / "storage_1" / "Annotations"  # no wall -> dropped
    storage.mkdir(parents=True)
    _write(storage / "chair_1.txt", _slab(rng, (0, 0, 0), (1, 1, 1), 20))
    hall = base / "Area_2" / "hallway_1" / "Annotations"      # corrupt -> reported, skipped
    hall.mkdir(parents=True)
    _write(hall / "wall_1.txt", _slab(rng, (0, 0, 0), (1, 1, 1), 20))
    (hall / "chair_1.txt").write_text("1 2 3 4 5 6\n1 2 3 4 5\n")
    return tmp_path, parts, offset


def test_converter_cli(stanford, capsys):
    root, parts, offset = stanford
    assert main(["convert", "--root", str(root), "--out", str(root / "out"), "--areas", "1", "2"]) == 0
    err = capsys.readouterr().err
    assert "storage_1" in err and "without walls" in err
    assert "hallway_1" in err and "broken" in err
    ds = S3DISDataset(str(root / "out"), "Area_1")
    assert ds.names == ["Area_1_office_1"] and len(S3DISDataset(str(root / "out"), "Area_2")) == 0
    scene = ds[0]

    # points: files in sorted order, shifted by the global minimum, rounded as written (4 decimals)
    order = sorted(parts)
    raw = np.concatenate([np.round(parts[k] + offset, 4) for k in order])
    shift = raw[:, :3].min(axis=0)
    np.testing.assert_allclose(scene["points"][:, :3], raw[:, :3] - shift, atol=2e-4)
    np.testing.assert_array_equal(scene["points"][:, 3:], raw[:, 3:])
    counts = [len(parts[k]) for k in order]
    assert scene["instance_mask"].tolist() == np.repeat(np.arange(1, len(order) + 1), counts).tolist()
    xyz = scene["points"][:, :3].astype(np.float64)
    ins = scene["instance_mask"]

    # boxes: chair and table (stairs is clutter), AABB of their points
    assert sorted(scene["labels"].tolist()) == [CLASSES.index("table"), CLASSES.index("chair")]
    for box, label in zip(scene["boxes"], scene["labels"]):
        k = order.index("chair_1" if CLASSES[label] == "chair" else "table_1") + 1
        lo, hi = xyz[ins == k].min(0), xyz[ins == k].max(0)
        np.testing.assert_allclose(box, np.r_[(lo + hi) / 2, hi - lo], atol=1e-5)

    # walls: AABB with the thin extent collapsed to the centre plane, z clamped to scene quantiles
    qlo, qhi = np.quantile(xyz[:, 2], [0.005, 0.995])
    assert len(scene["walls"]) == 2 and len(scene["horizontal"]) == 2 and scene["n_quads_eval"] == 4
    for name, along in (("wall_1", 0), ("wall_2", 1)):
        p = xyz[ins == order.index(name) + 1]
        lo, hi, c = p.min(0), p.max(0), (p.min(0) + p.max(0)) / 2
        expected = []
        for end in (lo[along], hi[along]):
            for z in (max(lo[2], qlo), min(hi[2], qhi)):
                v = c.copy()
                v[along], v[2] = end, z
                expected.append(v)
        expected = np.array(expected)
        match = [np.abs(np.sort(w, 0) - np.sort(expected, 0)).max() < 1e-4 for w in scene["walls"]]
        assert sum(match) == 1, name
    for name in ("floor_1", "ceiling_1"):
        p = xyz[ins == order.index(name) + 1]
        zc = np.clip((p[:, 2].min() + p[:, 2].max()) / 2, qlo, qhi)
        assert any(np.allclose(h[:, 2], zc, atol=1e-5) and np.allclose(h[:, :2].min(0), p[:, :2].min(0), atol=1e-5)
                   for h in scene["horizontal"])
    # the floor is at z ~ 0 after the shift
    assert abs(scene["horizontal"][:, :, 2].min()) < 0.05

    train = build_dataset("s3dis", str(root / "out"), "Area_1", augment=True)
    out = train[0]
    assert out["points"].shape == (100000, 6) and 1.0 < out["points"][:, 3:].max() <= 255


def test_stray_byte_and_corrupt_rows(tmp_path):
    rows = np.array([[0.5, 1.5, 2.5, 10, 20, 30], [1, 2, 3, 40, 50, 60]])
    _write(tmp_path / "a.txt", rows, stray_at=1)
    assert b"\x10" in (tmp_path / "a.txt").read_bytes()
    np.testing.assert_allclose(read_instance_file(tmp_path / "a.txt"), rows)
    (tmp_path / "b.txt").write_text("1 2 3 4 5 6\n7 8 9 10 11\n")
    with pytest.raises(CorruptSceneError, match="b.txt"):
        read_instance_file(tmp_path / "b.txt")
    (tmp_path / "c.txt").write_text("1 2 3 4 5\n7 8 9 10 11\n")
    with pytest.raises(CorruptSceneError, match="expected 6"):
        read_instance_file(tmp_path / "c.txt")


def test_reader_and_converter_errors(tmp_path):
    with pytest.raises(FileNotFoundError, match="does not exist"):
        S3DISDataset(str(tmp_path / "missing"))
    with pytest.raises(FileNotFoundError, match="s3dis_infos_Area_5.pkl"):
        S3DISDataset(str(tmp_path), "val")
    with pytest.raises(ValueError, match="split"):
        S3DISDataset(str(tmp_path), "Area_x")
    with pytest.raises(FileNotFoundError, match="Area_<k>"):
        main(["convert", "--root", str(tmp_path), "--out", str(tmp_path / "o")])

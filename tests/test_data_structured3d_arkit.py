"""Structured3D (SpatialLM text, hand-built tree) and ARKitScenes (the 536 real Omni-PQ annotations)."""
import glob
import json
import os

import numpy as np
import pytest
import trimesh

from tun3d.data.arkitscenes import ARKitScenesDataset, read_wall_boxes, wall_quads
from tun3d.data.dataset import CorruptSceneError, build_dataset
from tun3d.data.structured3d import Structured3DDataset, opening_boxes


def _right_of_walk(walls, centroid):
    d = walls[:, 1, :2] - walls[:, 0, :2]
    c = centroid[None, :2] - walls[:, 0, :2]
    return d[:, 0] * c[:, 1] - d[:, 1] * c[:, 0] <= 1e-6


# walls of a 2.369 x 1.388 room: wall_0/wall_2 use the real SpatialLM test-set lines (scene0004_01)
_LAYOUT = """<|layout_s|>wall_0=Wall(-5.539,-0.33,0.0,-3.17,-0.33,0.0,2.8,0.0)
wall_1=Wall(-3.17,-0.33,0.0,-3.17,1.058,0.0,2.8,0.0)
wall_2=Wall(-3.17,1.058,0.0,-5.539,1.058,0.0,2.8,0.0)
wall_3=Wall(-5.539,1.058,0.0,-5.539,-0.33,0.0,2.8,0.0)

door_0=Door(wall_1,-3.17,0.5,1.0,0.85,2.0)
window_0=Window(wall_0,-4.5,-0.33,1.5,1.2,1.0)
window_1=Window(wall_9,-4.5,-0.33,1.5,1.2,1.0)
bbox_0=Bbox(toilet,-4.7045,0.0121,0.4367,-3.14159,0.869,0.684,0.873)<|layout_e|>
"""


@pytest.fixture
def s3d_tree(tmp_path):
    rng = np.random.default_rng(0)
    (tmp_path / "pcd").mkdir()
    (tmp_path / "layout").mkdir()
    xyz = np.c_[rng.uniform(-5.5, -3.2, 500), rng.uniform(-0.3, 1.0, 500), rng.uniform(0, 2.8, 500)]
    rgb = rng.integers(10, 200, size=(500, 3)).astype(np.uint8)
    for sid in ("scene_00000", "scene_00001", "scene_03000"):
        trimesh.PointCloud(xyz, colors=np.c_[rgb, np.full(500, 255, np.uint8)]).export(tmp_path / "pcd" / f"{sid}.ply")
        (tmp_path / "layout" / f"{sid}.txt").write_text(_LAYOUT)
    (tmp_path / "split.csv").write_text("id,split\nscene_00000,train\nscene_00001,train\nscene_03000,test\n")
    return tmp_path, xyz, rgb


def test_structured3d_scene(s3d_tree):
    root, xyz, rgb = s3d_tree
    train = Structured3DDataset(str(root), "train")
    assert train.names == ["scene_00000", "scene_00001"]
    assert Structured3DDataset(str(root), "val").names == ["scene_03000"]  # TUN3D's name for test
    scene = train[0]
    np.testing.assert_allclose(scene["points"][:, :3], xyz, atol=1e-5)
    expected_rgb = (rgb - rgb.min()) / (rgb.max() - rgb.min()) * 255.0
    np.testing.assert_allclose(scene["points"][:, 3:], expected_rgb, atol=1e-3)
    assert scene["walls"].shape == (4, 4, 3) and scene["n_quads_eval"] == 4
    assert scene["horizontal"].shape == (0, 4, 3)
    assert _right_of_walk(scene["walls"], xyz[:, :2].mean(0)).all()
    np.testing.assert_allclose(np.sort(scene["walls"][:, :, 2], axis=1), [[0, 0, 2.8, 2.8]] * 4, atol=1e-6)
    # door on wall_1 (x = -3.17, along y): 0.85 wide, 2.0 high, centred at (y 0.5, z 1.0)
    assert scene["labels"].tolist() == [0, 1]  # window_1's wall is unknown: skipped
    np.testing.assert_allclose(scene["boxes"][0], [-3.17, 0.5, 1.0, 0.1, 0.85, 2.0], atol=1e-5)
    np.testing.assert_allclose(scene["boxes"][1], [-4.5, -0.33, 1.5, 1.2, 0.1, 1.0], atol=1e-5)
    assert scene["doors"].shape == (1, 4, 3) and scene["windows"].shape == (1, 4, 3)
    assert scene["classes"] == ("door", "window")
    out = build_dataset("structured3d", str(root), "train")[0]  # train pipeline: colours stay 0-255
    assert 0 <= out["points"][:, 3:].min() and out["points"][:, 3:].max() <= 255 and out["points"][:, 3:].max() > 1


def test_opening_boxes_min_size():
    quads = np.array([[[0, 0, 0], [1, 0, 0], [0, 0, 2], [1, 0, 2]],
                      [[0, 0, 1], [0.05, 0.05, 1], [0, 0, 1.03], [0.05, 0.05, 1.03]]])
    np.testing.assert_allclose(opening_boxes(quads), [[0.5, 0, 1, 1, 0.1, 2], [0.025, 0.025, 1.015, 0.1, 0.1, 0.1]],
                               atol=1e-6)


def test_structured3d_errors(s3d_tree, tmp_path_factory):
    root, _, _ = s3d_tree
    with pytest.raises(FileNotFoundError, match="does not exist"):
        Structured3DDataset(str(root / "nope"))
    empty = tmp_path_factory.mktemp("empty")
    with pytest.raises(FileNotFoundError, match="split.csv"):
        Structured3DDataset(str(empty))
    (root / "pcd" / "scene_00001.ply").write_bytes(b"ply\ngarbage")
    with pytest.raises(CorruptSceneError, match="scene_00001"):
        Structured3DDataset(str(root), "train")[1]
    (root / "layout" / "scene_00000.txt").unlink()
    with pytest.raises(FileNotFoundError, match="scene_00000"):
        Structured3DDataset(str(root), "train")[0]


# ------------------------------------------------------------------ ARKitScenes

def test_wall_quads_hand_computed():
    boxes = np.array([[-2.0, -1.5, 0.0, 4.0, 0.2, 1.4],    # thin in y: runs along x
                      [1.0, 2.0, 0.5, 0.3, 3.0, 1.0]])     # thin in x: runs along y
    np.testing.assert_allclose(wall_quads(boxes), [
        [[-4, -1.5, -0.7], [0, -1.5, -0.7], [-4, -1.5, 0.7], [0, -1.5, 0.7]],
        [[1, 0.5, 0], [1, 3.5, 0], [1, 0.5, 1], [1, 3.5, 1]]], atol=1e-6)
    np.testing.assert_allclose(wall_quads(boxes, (0.1, 2.5))[:, :, 2], [[0.1, 0.1, 2.5, 2.5]] * 2, atol=1e-6)


def test_all_real_annotations_parse(shared_data):
    files = sorted(glob.glob(os.path.join(shared_data, "omnipq/ARKitScenes/data/annotations/*.json")))
    assert len(files) == 536
    counts = []
    for path in files:
        boxes = read_wall_boxes(path)
        with open(path) as f:
            assert len(json.load(f)["labels"]) == len(boxes)
        counts.append(len(boxes))
        if not len(boxes):
            continue
        quads = wall_quads(boxes)
        width = np.linalg.norm(quads[:, 1] - quads[:, 0], axis=1)
        assert np.all((width > 0.1) & (width < 15)), path              # metres, room-sized
        assert np.all(boxes[:, 5] > 0.1) and np.all(np.min(boxes[:, 3:5], axis=1) < 1.1), path
        np.testing.assert_allclose(quads[:, 2, :2], quads[:, 0, :2])  # vertical
    counts = np.array(counts)
    assert (counts == 0).sum() < 60 and counts.max() <= 40 and np.median(counts[counts > 0]) >= 4


def test_arkitscenes_dataset(shared_data, tmp_path):
    root = os.path.join(shared_data, "omnipq/ARKitScenes")
    ds = ARKitScenesDataset(root)
    assert 400 < len(ds) < 535
    scene = ds[0]
    assert scene["points"].shape == (0, 6) and scene["boxes"].shape == (0, 6)
    assert scene["n_quads_eval"] == len(scene["walls"]) > 0
    assert _right_of_walk(scene["walls"], scene["walls"].reshape(-1, 3).mean(0)).all()
    # with a point cloud: z from its p5/p98, shifted so that p5 is the floor
    video = ds.names[0]
    pc_dir = tmp_path / video / f"{video}_offline_prepared_data"
    pc_dir.mkdir(parents=True)
    rng = np.random.default_rng(0)
    pts = np.c_[rng.uniform(-3, 3, (1000, 2)), rng.uniform(-1.2, 1.4, 1000)]
    np.save(pc_dir / f"{video}_pc.npy", pts)
    scene = ARKitScenesDataset(root, points_root=str(tmp_path))[0]
    p5, p98 = np.percentile(pts[:, 2], [5, 98])
    np.testing.assert_allclose(scene["points"][:, 2], pts[:, 2] - p5, atol=1e-5)
    np.testing.assert_allclose(np.sort(scene["walls"][:, :, 2], 1), [[0, 0, p98 - p5, p98 - p5]] * len(scene["walls"]),
                               atol=1e-5)
    with pytest.raises(ValueError, match="validation"):
        ARKitScenesDataset(root, "train")
    with pytest.raises(FileNotFoundError, match="file.txt"):
        ARKitScenesDataset(str(tmp_path))
    bad = tmp_path / "bad.json"
    bad.write_text('{"labels": [{"box3d": {}}]}')
    with pytest.raises(CorruptSceneError, match="bad.json"):
        read_wall_boxes(str(bad))

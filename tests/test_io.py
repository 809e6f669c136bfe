"""tun3d.io: SpatialLM text, JSON, PLY/GLB and bird's-eye-view exports."""
import json

import cv2
import numpy as np
import pytest
import torch
import trimesh

from tun3d.io.export import (FRAME, WALL_COLOR, Z_UP_TO_Y_UP, box_wireframe, class_color, from_json,
                             quad_mesh, to_json, write_ply, write_scene_glb)
from tun3d.io.plots import bev_png, render_png
from tun3d.io.spatiallm import format_layout, parse_layout

# Verbatim from the SpatialLM-Testset (HF manycore-research/SpatialLM-Testset, layout/scene0004_01.txt).
SCENE0004_01 = """\
wall_0=Wall(-5.539,-0.33,0.0,-3.17,-0.33,0.0,2.8,0.0)
wall_1=Wall(-5.539,-0.33,0.0,-5.539,1.543,0.0,2.8,0.0)
wall_2=Wall(-3.17,-0.33,0.0,-3.17,1.543,0.0,2.8,0.0)
wall_3=Wall(-5.539,1.543,0.0,-3.17,1.543,0.0,2.8,0.0)
door_0=Door(wall_2,-3.17,1.058,1.0,0.8500000204925536,2.000000029901266)
bbox_0=Bbox(toilet,-4.70451806640625,0.012130993843078614,0.4367034912109375,-3.141592502593994,0.8689640000000001,0.6842619999999999,0.873407)
bbox_1=Bbox(hand_sink,-3.387384765625,0.14171937561035156,1.19,-1.5707963705062866,0.9376254111528397,0.4499999970197678,1.68)
bbox_2=Bbox(shower,-4.90135107421875,1.4025606689453125,1.5,0.0,0.2499999920194745,0.2808785718841552,1.4000000361442566)
"""

# Lines from the SpatialLM-Dataset example scene_009924_02_2.txt (windows, '-0.0' yaw).
SCENE_009924_LINES = """\
wall_2=Wall(0.6079788208007812,-0.954134521484375,0.0,4.08797900390625,-0.954134521484375,0.0,2.7998610238558355,0.0)
window_0=Window(wall_2,3.1879788,-0.954134521484375,1.495,1.799999990000007,1.7900000999999999)
bbox_2=Bbox(dining_table_combination,3.2395618,1.2640954999999998,0.6715800000000001,-0.0,1.284858316199707,1.3035400390625,1.3431600341796874)
"""


def test_parse_real_scene0004_01():
    out = parse_layout(SCENE0004_01)
    assert out["n_skipped"] == 0
    assert out["walls"].dtype == np.float32 and out["walls"].shape == (4, 4, 3)
    assert out["wall_names"] == ["wall_0", "wall_1", "wall_2", "wall_3"]
    # wall_0: a=(-5.539,-0.33,0), b=(-3.17,-0.33,0), h=2.8 -> [a, b, a+h z, b+h z]
    np.testing.assert_allclose(out["walls"][0], [[-5.539, -0.33, 0.0], [-3.17, -0.33, 0.0],
                                                 [-5.539, -0.33, 2.8], [-3.17, -0.33, 2.8]], atol=1e-6)
    # door_0 on wall_2 (runs +y along x=-3.17): y = 1.058 -/+ 0.425, z = 1.0 -/+ 1.0
    assert out["door_wall"].tolist() == [2]
    np.testing.assert_allclose(out["doors"][0], [[-3.17, 0.633, 0.0], [-3.17, 1.483, 0.0],
                                                 [-3.17, 0.633, 2.0], [-3.17, 1.483, 2.0]], atol=1e-6)
    assert out["windows"].shape == (0, 4, 3) and out["window_wall"].shape == (0,)
    assert out["box_classes"] == ["toilet", "hand_sink", "shower"]
    np.testing.assert_allclose(out["boxes"][1], [-3.387384765625, 0.14171937561035156, 1.19,
                                                 0.9376254111528397, 0.4499999970197678, 1.68], rtol=1e-6)
    np.testing.assert_allclose(out["box_yaw"], [-3.141592502593994, -1.5707963705062866, 0.0], rtol=1e-6)


def test_parse_window_and_markers():
    out = parse_layout("<|layout_s|>" + SCENE_009924_LINES + "<|layout_e|>")
    assert out["n_skipped"] == 0
    assert out["window_wall"].tolist() == [0]  # index into the parsed walls, not the name's number
    w = out["windows"][0]
    np.testing.assert_allclose(w[1, 0] - w[0, 0], 1.799999990000007, rtol=1e-6)  # along +x like wall_2
    np.testing.assert_allclose([w[0, 2], w[2, 2]], [1.495 - 0.895, 1.495 + 0.895], rtol=1e-6)
    assert out["box_classes"] == ["dining_table_combination"] and out["box_yaw"][0] == 0.0


def test_parse_skips_blank_unknown_and_orphans():
    text = ("\n   \n" + SCENE0004_01.splitlines()[0] + "\n"
            "door_9=Door(wall_7,1,2,1,0.8,2.0)\n"          # unknown wall -> skipped
            "chair_0=Chair(1,2,3)\n"                        # unknown entity
            "wall_1=Wall(1,2,3)\n"                          # wrong argument count
            "bbox_0=Bbox(chair,1,2,x,0,1,1,1)\n"            # not a number
            "this is not a layout line\n"
            "bbox_1=Bbox(chair, 1, 2, 0.5, 0, 0.4, 0.5, 1)\n")  # spaces are fine
    out = parse_layout(text)
    assert out["n_skipped"] == 5
    assert out["walls"].shape == (1, 4, 3) and out["doors"].shape == (0, 4, 3)
    np.testing.assert_allclose(out["boxes"], [[1, 2, 0.5, 0.4, 0.5, 1]])
    assert parse_layout("")["walls"].shape == (0, 4, 3)
    with pytest.raises(TypeError, match="text"):
        parse_layout(b"wall_0=Wall(0,0,0,1,0,0,2,0)")


def test_format_parse_round_trip():
    walls = np.array([[[0, 0, 0], [4, 0, 0], [0, 0, 2.5], [4, 0, 2.5]],
                      [[4, 0, 0], [4, 3, 0], [4, 0, 2.5], [4, 3, 2.5]]], dtype=np.float32)
    doors = np.array([[[1, 0, 0], [2, 0, 0], [1, 0, 2], [2, 0, 2]]], dtype=np.float32)
    windows = np.array([[[4, 1, 1], [4, 2.5, 1], [4, 1, 2], [4, 2.5, 2]]], dtype=np.float32)
    boxes = np.array([[1, 1, 0.4, 0.6, 0.5, 0.8], [3, 2, 0.5, 1.2, 0.7, 1.0]], dtype=np.float32)
    names = ("chair", "table")
    text = format_layout(walls, boxes, [1, 0], names, doors=doors, windows=windows)
    assert text.splitlines()[0] == "wall_0=Wall(0.0,0.0,0.0,4.0,0.0,0.0,2.5,0.0)"
    assert "door_0=Door(wall_0,1.5,0.0,1.0,1.0,2.0)" in text
    assert "window_0=Window(wall_1,4.0,1.75,1.5,1.5,1.0)" in text
    assert text.splitlines()[-1] == "bbox_1=Bbox(chair,3.0,2.0,0.5,0.0,1.2,0.7,1.0)"
    out = parse_layout(text)
    assert out["n_skipped"] == 0
    np.testing.assert_allclose(out["walls"], walls, atol=1e-6)
    np.testing.assert_allclose(out["doors"], doors, atol=1e-6)
    np.testing.assert_allclose(out["windows"], windows, atol=1e-6)
    np.testing.assert_allclose(out["boxes"], boxes, atol=1e-6)
    assert out["box_classes"] == ["table", "chair"] and out["door_wall"].tolist() == [0]
    # a real file survives parse -> format -> parse (4-decimal text)
    real = parse_layout(SCENE0004_01)
    labels = np.arange(3)
    again = parse_layout(format_layout(real["walls"], real["boxes"], labels, real["box_classes"],
                                       doors=real["doors"], box_yaw=real["box_yaw"]))
    for key in ("walls", "doors", "boxes", "box_yaw"):
        np.testing.assert_allclose(again[key], real[key], atol=6e-5)
    assert again["door_wall"].tolist() == [2]


def test_format_rejects_bad_input():
    wall = np.zeros((1, 4, 3))
    with pytest.raises(ValueError, match="walls"):
        format_layout(np.zeros((2, 3, 3)))
    with pytest.raises(ValueError, match="class_names"):
        format_layout(wall, np.zeros((1, 6)), [0])
    with pytest.raises(ValueError, match="out of range"):
        format_layout(wall, np.zeros((1, 6)), [3], ("a",))
    with pytest.raises(ValueError, match="cannot be written"):
        format_layout(wall, np.zeros((1, 6)), [0], ("dining table",))
    with pytest.raises(ValueError, match="need at least one wall"):
        format_layout(np.zeros((0, 4, 3)), doors=np.zeros((1, 4, 3)))
    assert format_layout(np.zeros((0, 4, 3))) == ""


# ----------------------------------------------------------------------------- JSON, PLY, GLB, pictures

NAMES = ("chair", "table")


def small_scene(seed=0):
    """A 4 m x 3 m room (walls a->b with the room on the right), 2 boxes, floor points."""
    c = np.array([[0, 0], [0, 3], [4, 3], [4, 0]], dtype=np.float64)
    walls = np.array([[[*c[i], 0], [*c[(i + 1) % 4], 0], [*c[i], 2.5], [*c[(i + 1) % 4], 2.5]] for i in range(4)])
    boxes = np.array([[1.0, 2.0, 0.4, 0.6, 0.6, 0.8], [3.0, 1.0, 0.38, 1.2, 0.8, 0.76]])
    rng = np.random.default_rng(seed)
    xyz = np.c_[rng.uniform(0, 4, 500), rng.uniform(0, 3, 500), rng.uniform(0, 2.5, 500)]
    points = np.c_[xyz, rng.integers(0, 256, (500, 3))].astype(np.float32)
    return points, boxes, np.array([0, 1]), walls


def test_json_round_trip(tmp_path):
    _, boxes, labels, walls = small_scene()
    pred = {"boxes": torch.tensor(boxes, dtype=torch.float32), "labels": torch.tensor(labels),
            "scores": torch.tensor([0.9, 0.4]), "walls": walls.astype(np.float32),
            "wall_scores": np.array([1, .8, .7, .6])}
    out = to_json(pred, NAMES, path=tmp_path / "p.json")
    assert out["frame"] == FRAME and len(out["boxes"]) == 2 and len(out["walls"]) == 4
    assert out["boxes"][1] == {"center": pytest.approx([3.0, 1.0, 0.38]), "size": pytest.approx([1.2, 0.8, 0.76]),
                               "yaw": 0.0, "label": "table", "label_id": 1, "score": pytest.approx(0.4)}
    with open(tmp_path / "p.json") as f:
        assert json.load(f) == out
    back = from_json(tmp_path / "p.json")
    np.testing.assert_array_equal(back["boxes"], pred["boxes"].numpy())
    np.testing.assert_array_equal(back["walls"], pred["walls"])
    np.testing.assert_array_equal(back["labels"], labels)
    np.testing.assert_allclose(back["wall_scores"], [1, .8, .7, .6], rtol=1e-7)
    assert back["class_names_of_boxes"] == ["chair", "table"]
    empty = from_json(to_json({}, NAMES))
    assert empty["boxes"].shape == (0, 6) and empty["walls"].shape == (0, 4, 3)
    with pytest.raises(ValueError, match="out of range"):
        to_json({"boxes": boxes, "labels": [0, 5]}, NAMES)
    with pytest.raises(ValueError, match="differ in length"):
        to_json({"boxes": boxes, "labels": [0]}, NAMES)


def test_ply_round_trip(tmp_path):
    points, *_ = small_scene()
    write_ply(tmp_path / "p.ply", points)
    cloud = trimesh.load(tmp_path / "p.ply")
    np.testing.assert_array_equal(np.asarray(cloud.vertices, dtype=np.float32), points[:, :3])
    np.testing.assert_array_equal(np.asarray(cloud.colors)[:, :3], points[:, 3:].astype(np.uint8))
    with pytest.raises(ValueError, match="points"):
        write_ply(tmp_path / "q.ply", np.zeros((3, 4)))


def test_box_wireframe_and_quad_mesh():
    mesh = box_wireframe([1, 2, 3, 2.0, 1.0, 0.5], thickness=0.02)
    assert len(mesh.vertices) == 96 and len(mesh.faces) == 144
    np.testing.assert_allclose(mesh.bounds, [[-0.01, 1.49, 2.74], [2.01, 2.51, 3.26]])
    _, _, _, walls = small_scene()
    quads = quad_mesh(walls)
    assert len(quads.faces) == 8
    # wall 0 runs (0,0)->(0,3): the room (+x) is on its right and the face normals point there
    np.testing.assert_allclose(quads.face_normals[:2], [[1, 0, 0], [1, 0, 0]], atol=1e-12)
    assert quads.area == pytest.approx(2 * 2.5 * (4 + 3))


def test_scene_glb_reloads(tmp_path):
    points, boxes, labels, walls = small_scene()
    doors = np.array([[[1.0, 3, 0], [2, 3, 0], [1, 3, 2], [2, 3, 2]]])
    write_scene_glb(tmp_path / "s.glb", points, boxes, labels, walls, NAMES, doors=doors)
    scene = trimesh.load(tmp_path / "s.glb", force="scene")
    names = set(scene.geometry)
    assert names == {"points", "box_0_chair", "box_1_table", "wall_0", "wall_1", "wall_2", "wall_3", "door_0"}
    cloud = scene.geometry["points"]
    np.testing.assert_allclose(cloud.vertices, points[:, :3], atol=1e-6)     # stored in the z-up frame
    np.testing.assert_array_equal(np.asarray(cloud.colors)[:, :3], points[:, 3:].astype(np.uint8))
    assert len(scene.geometry["box_1_table"].faces) == 144
    np.testing.assert_allclose(scene.geometry["box_1_table"].bounds,
                               [[2.39, 0.59, -0.01], [3.61, 1.41, 0.77]], atol=1e-6)
    for i in range(4):
        wall = scene.geometry[f"wall_{i}"]
        assert len(wall.faces) == 2
        np.testing.assert_allclose(wall.vertices, walls[i], atol=1e-6)
    assert list(scene.geometry["wall_0"].visual.material.baseColorFactor[:3]) == list(WALL_COLOR)
    assert list(scene.geometry["box_0_chair"].visual.material.baseColorFactor[:3]) == class_color(0).tolist()
    transform, _ = scene.graph["wall_0"]
    np.testing.assert_allclose(transform, Z_UP_TO_Y_UP)                        # viewers see y up
    world = trimesh.transform_points(walls[0], transform)
    assert np.allclose(world[2:, 1], 2.5)                                      # top edge at y = 2.5
    with pytest.raises(ValueError, match="class_names"):
        write_scene_glb(tmp_path / "t.glb", points, boxes, labels, walls, None)


def _world_to_pixel_bev(xy, lo, hi, size, margin=30):
    """Independent copy of the BEV fit rule (uniform scale, centred, y flipped) for the test."""
    scale = min((size[0] - 2 * margin) / (hi[0] - lo[0]), (size[1] - 2 * margin) / (hi[1] - lo[1]))
    centre = (np.asarray(lo) + hi) / 2
    return (size[0] / 2 + (xy[0] - centre[0]) * scale, size[1] / 2 - (xy[1] - centre[1]) * scale)


def test_bev_png(tmp_path):
    points, boxes, labels, walls = small_scene()
    img = bev_png(tmp_path / "b.png", points, boxes, labels, walls, NAMES,
                  gt={"boxes": boxes + 0.1, "walls": walls}, size=(640, 480))
    disk = cv2.cvtColor(cv2.imread(str(tmp_path / "b.png")), cv2.COLOR_BGR2RGB)
    assert disk.shape == (480, 640, 3)
    np.testing.assert_array_equal(disk, img)
    assert len(np.unique(img.reshape(-1, 3), axis=0)) > 50                     # not blank
    # room spans x [0,4], y [0,3] (boxes + 0.1 stay inside): wall 1 ((0,3)->(4,3)) mid-point pixel is wall blue
    u, v = _world_to_pixel_bev((2.0, 3.0), (0, 0), (4, 3), (640, 480))
    assert img[int(round(v)), int(round(u)) + 40].tolist() == list(WALL_COLOR)
    # the chair box's left edge (x = 0.7) at y = 1.8 is drawn in the chair colour
    u, v = _world_to_pixel_bev((0.7, 1.8), (0, 0), (4, 3), (640, 480))
    patch = img[int(round(v)) - 1:int(round(v)) + 2, int(round(u)) - 1:int(round(u)) + 2].reshape(-1, 3)
    assert class_color(0).tolist() in patch.tolist()
    assert img[2, 2].tolist() == [255, 255, 255]


def test_render_png(tmp_path):
    points, boxes, labels, walls = small_scene()
    points[:, 3:] = [255, 0, 0]
    write_scene_glb(tmp_path / "s.glb", points, boxes, labels, walls, NAMES)
    img = render_png(tmp_path / "s.glb", tmp_path / "r.png", size=(320, 240))
    assert cv2.imread(str(tmp_path / "r.png")).shape == (240, 320, 3)
    assert img[0, 0].tolist() == [255, 255, 255]
    colors = {tuple(c) for c in img.reshape(-1, 3).tolist()}
    assert (255, 0, 0) in colors and len(colors) > 10        # points, shaded walls and boxes
    # top view: the points fill the room's rectangle; the walls are seen edge-on
    top = render_png(tmp_path / "s.glb", tmp_path / "t.png", size=(320, 240), elev=90, azim=-90)
    red = np.all(top == [255, 0, 0], axis=-1)
    rows, cols = np.nonzero(red)
    assert (cols.max() - cols.min()) / (rows.max() - rows.min()) == pytest.approx(4 / 3, rel=0.05)

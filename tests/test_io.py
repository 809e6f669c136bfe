"""tun3d.io: SpatialLM text, JSON, PLY/GLB and bird's-eye-view exports."""
import numpy as np
import pytest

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

import json

import pytest

from tun3d.model.configs import (CONFIG_NAMES, S3DIS_CLASSES, SCANNET_CLASSES, ModelConfig,
                                 get_config)


def test_scannet_s3dis_union_is_sorted_20_classes():
    cfg = get_config("scannet_s3dis")
    union = cfg.classes
    assert len(union) == 20 and list(union) == sorted(set(SCANNET_CLASSES) | set(S3DIS_CLASSES))
    assert "bookcase" in union and "board" in union and "bookshelf" in union


def test_class_slicing_columns():
    cfg = get_config("scannet_s3dis")
    union = cfg.classes
    for name, classes in (("scannet", SCANNET_CLASSES), ("s3dis", S3DIS_CLASSES)):
        cols = cfg.class_columns(name)
        assert [union[c] for c in cols] == list(classes)
    # shared names share a column
    s, t = cfg.class_columns("scannet"), cfg.class_columns("s3dis")
    assert s[SCANNET_CLASSES.index("table")] == t[S3DIS_CLASSES.index("table")]
    assert s[SCANNET_CLASSES.index("chair")] == t[S3DIS_CLASSES.index("chair")]


def test_reference_settings():
    cfg = get_config("scannet_s3dis")
    sc, s3 = cfg.dataset("scannet"), cfg.dataset("s3dis")
    assert (sc.det_weight, sc.layout_weight, s3.det_weight, s3.layout_weight) == (1.0, 0.25, 1.0, 0.2)
    assert sc.label2level == (0, 1, 0, 1, 1, 0, 1, 1, 0, 1, 1, 1, 0, 0, 0, 0, 1, 0)
    assert s3.label2level == (1, 0, 1, 1, 0)
    assert cfg.voxel_size == 0.01 and cfg.backbone_planes == (64, 128, 128, 128)
    assert cfg.backbone_blocks == (3, 4, 6, 3) and cfg.n_z_quantiles == 10
    t = cfg.test
    assert (t.nms_pre, t.score_thr, t.iou_thr, t.nms_pre_layout, t.score_thr_layout, t.nms_radius,
            t.iou_thr_layout) == (1000, 0.01, 0.5, 70, 0.5, 0.75, None)
    s = get_config("structured3d")
    assert s.classes == ("door", "window") and s.color_mean == 127.5
    assert (s.datasets[0].det_weight, s.datasets[0].layout_weight) == (0.75, 0.25)
    assert (s.test.iou_thr, s.test.score_thr, s.test.nms_pre_layout, s.test.nms_radius,
            s.test.iou_thr_layout) == (0.15, 0.35, 150, 0.1, 0.1)
    assert get_config("synthetic").classes == tuple(sorted(SCANNET_CLASSES))


@pytest.mark.parametrize("name", CONFIG_NAMES)
def test_json_round_trip(name):
    cfg = get_config(name)
    assert ModelConfig.from_dict(json.loads(json.dumps(cfg.to_dict()))) == cfg


def test_dataset_of_scene():
    cfg = get_config("scannet_s3dis")
    assert cfg.dataset_of({"classes": S3DIS_CLASSES}).name == "s3dis"
    assert cfg.dataset_of({"classes": SCANNET_CLASSES}).name == "scannet"
    assert cfg.dataset_of({"dataset": "s3dis", "classes": ()}).name == "s3dis"
    with pytest.raises(ValueError, match="match no dataset"):
        cfg.dataset_of({"name": "x", "classes": ("door", "window")})
    with pytest.raises(KeyError):
        cfg.dataset("nope")


def test_bad_configs():
    with pytest.raises(ValueError, match="unknown config"):
        get_config("nope")
    with pytest.raises(ValueError, match="label2level"):
        get_config("scannet").replace(datasets=({"name": "x", "classes": ("a", "b"), "label2level": (0,)},))

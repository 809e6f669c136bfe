"""Transforms: geometry stays consistent (points in boxes, walls on their points, orientation rule),
exact values against direct numpy formulas, determinism, collate."""
import numpy as np
import pytest
import torch

from tun3d.data import transforms as T
from tun3d.data.dataset import SceneDataset, collate, make_scene

CLASSES = ("a", "b", "c")


def _right_of_walk(walls, centroid):
    d = walls[:, 1, :2] - walls[:, 0, :2]
    c = centroid[None, :2] - walls[:, 0, :2]
    return d[:, 0] * c[:, 1] - d[:, 1] * c[:, 0] <= 1e-6


def _room(seed=0, n_box=40, n_wall=60):
    """A rectangular room (4 walls, floor) with 3 boxes; points sampled inside the boxes and on the
    walls; instance_mask = 1..3 for box points, 10+k for points of wall k."""
    rng = np.random.default_rng(seed)
    x0, x1, y0, y1, h = -2.0, 3.0, -1.5, 2.5, 2.7
    corners = np.array([[x0, y0], [x1, y0], [x1, y1], [x0, y1]])
    walls = []
    for k in range(4):
        a, b = corners[k], corners[(k + 1) % 4]
        walls.append([[*a, 0], [*b, 0], [*a, h], [*b, h]])
    walls = np.array(walls)[:, [3, 0, 1, 2]]  # scrambled vertex order: the reader must orient
    boxes = np.array([[0, 0, 0.4, 0.8, 0.6, 0.8], [1.5, 1.0, 0.5, 1.2, 0.5, 1.0],
                      [-1, 1.5, 1.0, 0.4, 0.4, 2.0]])
    pts, ins = [], []
    for k, b in enumerate(boxes):
        pts.append(b[:3] + rng.uniform(-0.5, 0.5, size=(n_box, 3)) * b[3:])
        ins += [k + 1] * n_box
    for k in range(4):
        a, b = corners[k], corners[(k + 1) % 4]
        t, z = rng.uniform(0, 1, n_wall), rng.uniform(0, h, n_wall)
        pts.append(np.c_[a + t[:, None] * (b - a), z])
        ins += [10 + k] * n_wall
    xyz = np.concatenate(pts)
    rgb = rng.integers(0, 256, size=(len(xyz), 3))
    floor = np.array([[[x0, y0, 0], [x1, y0, 0], [x0, y1, 0], [x1, y1, 0]]])
    return make_scene("room", np.c_[xyz, rgb], boxes, [0, 1, 2], walls, floor, 5, CLASSES, "scannet",
                      instance_mask=ins, semantic_mask=np.zeros(len(xyz)))


def _inside(xyz, box, eps=1e-5):
    return np.all(np.abs(xyz - box[:3]) <= box[3:] / 2 + eps, axis=1)


def _plane_distance(xyz, quad):
    n = np.cross(quad[1] - quad[0], quad[2] - quad[0])
    return np.abs((xyz - quad[0]) @ (n / np.linalg.norm(n)))


def _check_geometry(scene):
    xyz, ins = scene["points"][:, :3].astype(np.float64), scene["instance_mask"]
    for k, box in enumerate(scene["boxes"]):
        assert _inside(xyz[ins == k + 1], box).all(), f"box {k}"
    for k in range(4):
        on = xyz[ins == 10 + k]
        if not len(on):
            continue
        dists = [_plane_distance(on, w).max() for w in scene["walls"]]
        assert min(dists) < 1e-4, f"wall {k}: {min(dists)}"
    assert _right_of_walk(scene["walls"], scene["points"][:, :2].mean(0)).all()
    w = scene["walls"]
    assert np.all(w[:, :2, 2] <= w[:, 2:, 2].min(axis=1, keepdims=True) + 1e-6)
    np.testing.assert_allclose(w[:, 2, :2], w[:, 0, :2], atol=1e-5)  # a_top above a_bottom
    np.testing.assert_allclose(w[:, 3, :2], w[:, 1, :2], atol=1e-5)


def test_orient_walls_hand_computed():
    # wall along +x at y = -1, centroid at the origin (on its left) -> a and b swap
    wall = np.array([[[0, -1, 3], [2, -1, 0], [0, -1, 0], [2, -1, 3]]], dtype=np.float32)
    out = T.orient_walls(wall, np.zeros(3))
    np.testing.assert_array_equal(out[0], [[2, -1, 0], [0, -1, 0], [2, -1, 3], [0, -1, 3]])
    # centroid below the wall line (on its right walking +x): a stays the lower-x end
    out = T.orient_walls(wall, np.array([1.0, -5.0]))
    np.testing.assert_array_equal(out[0], [[0, -1, 0], [2, -1, 0], [0, -1, 3], [2, -1, 3]])
    assert T.orient_walls(np.zeros((0, 4, 3)), np.zeros(2)).shape == (0, 4, 3)
    with pytest.raises(ValueError, match="walls"):
        T.orient_walls(np.zeros((2, 3, 3)), np.zeros(2))
    with pytest.raises(ValueError, match="centroid"):
        T.orient_walls(wall, np.zeros(4))
    # one centroid per wall (several scenes' walls at once): each wall by its own
    both = T.orient_walls(np.concatenate([wall, wall]), np.array([[0.0, 0.0], [1.0, -5.0]]))
    np.testing.assert_array_equal(both, np.concatenate([T.orient_walls(wall, np.zeros(2)), out]))
    with pytest.raises(ValueError, match="one per wall"):
        T.orient_walls(np.concatenate([wall] * 3), np.zeros((2, 2)))


def test_reader_scene_is_oriented():
    _check_geometry(_room())


@pytest.mark.parametrize("p", [(1.0, 0.0), (0.0, 1.0), (1.0, 1.0)])
def test_flips_mirror_geometry_and_keep_orientation(p):
    scene = _room()
    out = T.random_flip(scene, np.random.default_rng(0), p_x=p[0], p_y=p[1])
    sign = np.array([-1 if p[0] else 1, -1 if p[1] else 1, 1])
    np.testing.assert_allclose(out["points"][:, :3], scene["points"][:, :3] * sign, atol=1e-6)
    np.testing.assert_allclose(out["boxes"][:, :3], scene["boxes"][:, :3] * sign, atol=1e-6)
    np.testing.assert_array_equal(out["boxes"][:, 3:], scene["boxes"][:, 3:])
    mirrored = scene["walls"] * sign
    for w in out["walls"]:  # same vertex sets, possibly in another order
        assert any(np.allclose(np.sort(w, 0), np.sort(m, 0)) for m in mirrored)
    np.testing.assert_allclose(out["horizontal"], scene["horizontal"] * sign)
    _check_geometry(out)
    assert np.array_equal(scene["points"], _room()["points"])  # input untouched


def test_rotate_scale_translate_matches_matrix():
    scene = _room()
    out = T.rotate_scale_translate(scene, np.random.default_rng(5), rot_range=(-0.3, 0.3))
    rng = np.random.default_rng(5)  # same draws, in the documented order
    angle, scale, shift = rng.uniform(-0.3, 0.3), rng.uniform(0.9, 1.1), rng.normal(0, 0.1, 3)
    m = np.eye(4)
    m[:3, :3] = scale * np.array([[np.cos(angle), -np.sin(angle), 0], [np.sin(angle), np.cos(angle), 0],
                                  [0, 0, 1]])
    m[:3, 3] = shift
    apply = lambda x: (np.c_[x, np.ones(len(x))] @ m.T)[:, :3]  # noqa: E731
    np.testing.assert_allclose(out["points"][:, :3], apply(scene["points"][:, :3]), atol=1e-5)
    np.testing.assert_allclose(out["walls"].reshape(-1, 3), apply(scene["walls"].reshape(-1, 3)), atol=1e-5)
    np.testing.assert_allclose(out["boxes"][:, :3], apply(scene["boxes"][:, :3]), atol=1e-5)
    # sizes: the axis-aligned box enclosing the rotated box's 8 corners
    for b, got in zip(scene["boxes"], out["boxes"]):
        corners = b[:3] + np.array(np.meshgrid([-.5, .5], [-.5, .5], [-.5, .5])).reshape(3, -1).T * b[3:]
        rc = apply(corners)
        np.testing.assert_allclose(got[3:], rc.max(0) - rc.min(0), atol=1e-5)
    _check_geometry(out)  # a 0.3 rad turn still keeps points in the enlarged boxes


def test_sampling():
    scene = _room()
    n = len(scene["points"])
    for seed in range(5):
        out = T.sample_fraction(scene, np.random.default_rng(seed))
        assert 0.33 * n - 1 <= len(out["points"]) <= n
        rows = {tuple(r) for r in out["points"]}
        assert len(rows) == len(out["points"])  # without replacement (all input rows are distinct)
        assert len(out["instance_mask"]) == len(out["points"]) == len(out["semantic_mask"])
        _check_geometry(out)
    out = T.sample_count(scene, np.random.default_rng(0), count=2 * n)
    assert len(out["points"]) == 2 * n  # with replacement when the scene has fewer points
    out = T.sample_count(scene, np.random.default_rng(0), count=50)
    assert len({tuple(r) for r in out["points"]}) == 50
    with pytest.raises(ValueError, match="count"):
        T.sample_count(scene, np.random.default_rng(0), count=0)
    with pytest.raises(ValueError, match="min_fraction"):
        T.sample_fraction(scene, np.random.default_rng(0), min_fraction=0)


@pytest.mark.parametrize("dataset", ["scannet", "s3dis", "structured3d", "synthetic"])
def test_train_pipeline_keeps_geometry(dataset):
    scene = _room()
    pipe = T.train_transform(dataset)
    for seed in range(8):
        out = pipe(scene, np.random.default_rng(seed))
        _check_geometry(out)
        assert out["points"].dtype == np.float32 and out["walls"].dtype == np.float32
        assert out["points"][:, 3:].min() >= 0 and out["points"][:, 3:].max() <= 255
    if dataset == "s3dis":
        assert len(out["points"]) == 100000
    with pytest.raises(ValueError, match="unknown dataset"):
        T.train_transform("kitti")


@pytest.mark.parametrize("dataset", ["scannet", "s3dis"])
def test_transforms_write_into_no_array_they_are_given(dataset):
    """Outputs may share unchanged arrays with the input, so no transform may write into one:
    each step of the pipeline gets read-only arrays, which raise at any such write."""
    steps = T.train_transform(dataset).steps + [(T.random_flip, {"p_x": 1.0, "p_y": 1.0})]
    for fn, kwargs in steps:
        scene = _room()
        for value in scene.values():
            if isinstance(value, np.ndarray):
                value.flags.writeable = False
        before = {k: v.copy() for k, v in scene.items() if isinstance(v, np.ndarray)}
        for seed in range(4):
            fn(scene, np.random.default_rng(seed), **kwargs)
        for key, value in before.items():
            np.testing.assert_array_equal(scene[key], value, err_msg=f"{fn.__name__}: {key}")


class _Rooms(SceneDataset):
    dataset, classes = "scannet", CLASSES

    def __init__(self, **kw):
        super().__init__(**kw)
        self.names = ["r0", "r1"]

    def load(self, index):
        return _room(seed=index)


def test_dataset_seeding_and_collate():
    ds = _Rooms(transform=T.train_transform("scannet"), seed=3)
    a, b = ds[1], ds[1]
    np.testing.assert_array_equal(a["points"], b["points"])
    ds.set_epoch(1)
    assert len(ds[1]["points"]) != len(a["points"]) or not np.array_equal(ds[1]["points"], a["points"])
    with pytest.raises(IndexError):
        ds[2]
    batch = collate([ds[0], ds[1]])
    assert isinstance(batch["points"][0], torch.Tensor) and batch["points"][0].dtype == torch.float32
    assert batch["labels"][1].dtype == torch.int64 and batch["walls"][0].shape[1:] == (4, 3)
    assert batch["n_quads_eval"].tolist() == [5, 5] and batch["name"] == ["room", "room"]
    loader = torch.utils.data.DataLoader(ds, batch_size=2, collate_fn=collate)
    assert len(next(iter(loader))["boxes"]) == 2
    with pytest.raises(ValueError):
        collate([])


@pytest.mark.parametrize("dataset", ["scannet", "s3dis", "structured3d", "synthetic"])
def test_pipelines_keep_colours_in_0_255(dataset):
    """Colour normalisation belongs to the model (tun3d.model.collate): a pipeline that also
    normalised would feed the network rgb / 255^2."""
    scene = _room()
    rgb = {tuple(c) for c in scene["points"][:, 3:].tolist()}
    for pipeline in (T.train_transform(dataset), T.test_transform(dataset)):
        out = pipeline(scene, np.random.default_rng(1))
        assert {tuple(c) for c in out["points"][:, 3:].tolist()} <= rgb

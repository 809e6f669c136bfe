"""tun3d.data.synthetic: ground truth consistent with the geometry, trajectories, writer round trip, CLI."""
import os
import subprocess
import sys

import cv2
import numpy as np
import pytest
import shapely

from tun3d.data.dataset import build_dataset
from tun3d.data.synthetic import (OUTSIDE_COLOR, SCANNET18, SCANNET_K, ensure_synthetic_tree, floor_plan,
                                  floor_quads, generate_scene, look_pose, render_frames, trajectory,
                                  write_scannet_tree)
from tun3d.data.synthetic.__main__ import main as cli_main
from tun3d.data.synthetic.mesh import KIND_CEILING, KIND_FLOOR, KIND_OBJECT, KIND_WALL

NOISE = 0.003
TOL = 3 * NOISE + 1e-4  # a point moves 3 std at most
CASES = [(0, "rect", False), (1, "L", True), (2, "T", False), (3, "U", True), (4, None, None)]
REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


@pytest.fixture(scope="module")
def scenes():
    return [generate_scene(seed, shape=shape, slanted=slanted, max_points=40_000, noise=NOISE)
            for seed, shape, slanted in CASES]


def _read_tree(root, split):
    """The tree read back by the project's ScanNet reader (no augmentation)."""
    ds = build_dataset("synthetic", str(root), split, augment=False)
    return [ds.load(i) for i in range(len(ds))]


def test_keys_types_and_counts(scenes):
    for s in scenes:
        n, g = len(s["points"]), len(s["boxes"])
        assert s["points"].dtype == np.float32 and s["points"].shape == (n, 6) and 1000 < n <= 40_000
        assert s["boxes"].dtype == np.float32 and s["boxes"].shape == (g, 6) and g >= 3
        assert s["labels"].dtype == np.int64 and s["labels"].shape == (g,)
        assert s["walls"].dtype == np.float32 and s["walls"].shape[1:] == (4, 3)
        assert s["horizontal"].dtype == np.float32 and s["horizontal"].shape[1:] == (4, 3)
        assert len(s["horizontal"]) % 2 == 0 and len(s["horizontal"]) >= 2
        assert s["n_quads_eval"] == len(s["walls"]) + 2  # SceneCAD: walls + 1 floor + 1 ceiling polygon
        o = len(s["openings"])
        assert s["openings"].dtype == np.float32 and s["openings"].shape == (o, 4, 3)
        assert s["opening_wall"].shape == s["opening_instance"].shape == (o,)
        assert s["classes"] == SCANNET18 and np.all((0 <= s["labels"]) & (s["labels"] < 18))
        assert s["instance_mask"].shape == (n,) and s["semantic_mask"].shape == (n,)
        assert np.all((s["points"][:, 3:] >= 0) & (s["points"][:, 3:] <= 255))
        assert len(s["mesh"].faces) == len(s["face_kind"]) == len(s["face_instance"])
        # every box keeps enough points and every point's labels agree with its box
        inst = s["instance_mask"]
        assert set(np.unique(inst[inst >= 0])) == set(range(g))
        np.testing.assert_array_equal(s["semantic_mask"][inst >= 0], s["labels"][inst[inst >= 0]])
        assert np.all(s["semantic_mask"][inst < 0] == -1)
        assert np.all(s["face_kind"][s["point_face"]][inst >= 0] == KIND_OBJECT)
    shapes = [len(s["floor_polygon"]) for s in scenes]
    assert shapes[0] == 4 and shapes[1] == 7 and shapes[2] == 8 and shapes[3] == 9  # rect, L+cut, T, U+cut


def test_boxes_hold_their_points_and_only_those(scenes):
    for s in scenes:
        xyz, inst = s["points"][:, :3], s["instance_mask"]
        lo, hi = s["boxes"][:, :3] - s["boxes"][:, 3:] / 2, s["boxes"][:, :3] + s["boxes"][:, 3:] / 2
        for i in range(len(s["boxes"])):
            own = xyz[inst == i]
            assert np.all(own >= lo[i] - TOL) and np.all(own <= hi[i] + TOL), (s["name"], i)
            # the box is tight: its points reach every face (within noise + sampling gaps)
            assert np.all(own.min(0) - lo[i] < 0.1) and np.all(hi[i] - own.max(0) < 0.1)
            inside = np.all((xyz > lo[i] + TOL) & (xyz < hi[i] - TOL), axis=1)
            assert np.all(inst[inside] == i), (s["name"], SCANNET18[s["labels"][i]],
                                               np.unique(inst[inside]))


def test_no_points_inside_solid_parts(scenes):
    for s in scenes:
        xyz = s["points"][:, :3]
        lo, hi = s["parts"][:, :3], s["parts"][:, 3:]
        assert np.all(np.isin(s["part_instance"], np.arange(len(s["boxes"]))))
        for q in range(len(lo)):
            inside = np.all((xyz > lo[q] + TOL) & (xyz < hi[q] - TOL), axis=1)
            assert not inside.any(), (s["name"], SCANNET18[s["labels"][s["part_instance"][q]]], inside.sum())
        # the parts make up the boxes
        for i, box in enumerate(s["boxes"]):
            mine = s["parts"][s["part_instance"] == i]
            np.testing.assert_allclose(np.r_[mine[:, :3].min(0), mine[:, 3:].max(0)],
                                       np.r_[box[:3] - box[3:] / 2, box[:3] + box[3:] / 2], atol=1e-5)


def test_walls_floor_ceiling_lie_on_their_points(scenes):
    for s in scenes:
        xyz = s["points"][:, :3].astype(np.float64)
        kind = s["face_kind"][s["point_face"]]
        wall = s["face_wall"][s["point_face"]]
        height = s["height"]
        assert np.all(np.abs(xyz[kind == KIND_FLOOR, 2]) <= TOL)  # the floor at z = 0
        assert np.all(np.abs(xyz[kind == KIND_CEILING, 2] - height) <= TOL)
        assert xyz[:, 2].min() >= -TOL and xyz[:, 2].max() <= height + TOL
        seen = 0
        for w, quad in enumerate(s["walls"].astype(np.float64)):
            pts = xyz[wall == w]
            if len(pts) < 20:
                continue
            seen += 1
            a, b = quad[0], quad[1]
            t = (b - a)[:2] / np.linalg.norm((b - a)[:2])
            normal = np.array([t[1], -t[0]])
            dist = (pts[:, :2] - a[:2]) @ normal
            assert np.all(np.abs(dist) < 0.01), (s["name"], w, np.abs(dist).max())
            along = (pts[:, :2] - a[:2]) @ t
            assert along.min() > -TOL and along.max() < np.linalg.norm((b - a)[:2]) + TOL
            assert pts[:, 2].min() > -TOL and pts[:, 2].max() < quad[2, 2] + TOL
        assert seen >= len(s["walls"]) - 1
        # the meshed floor and ceiling are the floor plan, tiles facing into the room
        area, normals = s["mesh"].area_faces, s["mesh"].face_normals
        assert area.min() > 1e-9  # no degenerate triangles
        for kind, up in ((KIND_FLOOR, 1.0), (KIND_CEILING, -1.0)):
            sel = s["face_kind"] == kind
            assert np.isclose(area[sel].sum(), shapely.Polygon(s["floor_polygon"]).area, rtol=1e-5)
            np.testing.assert_allclose(normals[sel][:, 2], up, atol=1e-6)
        # no point outside the room
        room = shapely.Polygon(s["floor_polygon"]).buffer(TOL)
        assert shapely.contains_xy(room, xyz[:, 0], xyz[:, 1]).all()


def _in_convex(quad, xy, eps):
    """Points xy [N,2] inside a convex counter-clockwise quad [4,2] (by more than -eps m) -> bool [N]."""
    a, b = quad, np.roll(quad, -1, axis=0)
    edge = np.linalg.norm(b - a, axis=1)
    cross = ((b - a)[None, :, 0] * (xy[:, None, 1] - a[None, :, 1])
             - (b - a)[None, :, 1] * (xy[:, None, 0] - a[None, :, 0]))
    return np.all((cross > -eps * edge) | (edge < 1e-12), axis=1)  # a repeated vertex: no edge


def _check_cover(quads, polygon, rng):
    """quads [Q,4,2] are convex, counter-clockwise and tile ``polygon`` [P,2] without overlap."""
    room = shapely.Polygon(polygon)
    for q in quads:
        e = np.roll(q, -1, axis=0) - q
        e = e[np.linalg.norm(e, axis=1) > 1e-12]
        assert len(e) >= 3
        assert np.all(e[:, 0] * np.roll(e, -1, 0)[:, 1] - e[:, 1] * np.roll(e, -1, 0)[:, 0] > 0)
    polys = [shapely.Polygon(q) for q in quads]
    assert np.isclose(sum(p.area for p in polys), room.area, rtol=1e-9)
    assert shapely.union_all(polys).symmetric_difference(room).area < 1e-9 * room.area
    # random points: in the polygon <=> in exactly one quad (numpy half-plane tests)
    x0, y0, x1, y1 = room.bounds
    xy = rng.uniform((x0 - 0.5, y0 - 0.5), (x1 + 0.5, y1 + 0.5), size=(20_000, 2))
    hits = np.stack([_in_convex(q, xy, 0.0) for q in quads]).sum(0)
    np.testing.assert_array_equal(hits, shapely.contains_xy(room, xy[:, 0], xy[:, 1]).astype(int))


def test_floor_and_ceiling_quads_cover_the_plan(scenes):
    rng = np.random.default_rng(0)
    for s, expected in zip(scenes, (1, 3, 2, 4)):  # rect, L + cut corner, T, U + cut corner
        hor = s["horizontal"].astype(np.float64)
        floor, ceiling = hor[: len(hor) // 2], hor[len(hor) // 2:]
        assert len(floor) == expected, s["name"]
        np.testing.assert_allclose(floor[..., 2], 0.0)
        np.testing.assert_allclose(ceiling[..., 2], s["height"], rtol=1e-6)
        np.testing.assert_allclose(ceiling[..., :2], floor[..., :2])
        _check_cover(floor[..., :2], s["floor_polygon"], rng)
        # every sampled floor (ceiling) point lies on a floor (ceiling) quad
        kind = s["face_kind"][s["point_face"]]
        for quads, k in ((floor, KIND_FLOOR), (ceiling, KIND_CEILING)):
            xy = s["points"][kind == k, :2].astype(np.float64)
            assert len(xy) > 100
            assert np.stack([_in_convex(q[:, :2], xy, TOL) for q in quads]).any(0).all()
        # rectilinear parts of a plan become rectangles
        if s["name"] in (scenes[0]["name"], scenes[2]["name"]):
            for q in floor:
                assert np.all(np.min(np.abs(np.roll(q, -1, 0) - q)[:, :2], axis=1) < 1e-6)


def test_floor_quads_of_any_simple_polygon():
    rng = np.random.default_rng(1)
    for _ in range(10):  # star-shaped polygons with 5-14 vertices, no two alike in x or y
        n = int(rng.integers(5, 15))
        angle = np.sort(rng.uniform(0, 2 * np.pi, n))
        radius = rng.uniform(1.0, 4.0, n)
        ring = np.stack([radius * np.cos(angle), radius * np.sin(angle)], 1)
        quads = floor_quads(shapely.Polygon(ring))
        _check_cover(quads, ring, rng)
        assert len(quads) <= n  # slab pieces merged: a handful, not a fine grid
    # rectilinear plans: rectangles, as few as the plan needs
    for shape, count in (("rect", 1), ("L", 2), ("T", 2), ("U", 3)):
        plan = floor_plan(np.random.default_rng(7), shape, slanted=False)
        quads = floor_quads(plan)
        assert len(quads) == count
        _check_cover(quads, np.asarray(plan.exterior.coords)[:-1], rng)
    # slabs at x = 1 merge back into one rectangle, without the straight-edge vertex (1, 0)
    np.testing.assert_allclose(floor_quads(shapely.Polygon([(0, 0), (1, 0), (2, 0), (2, 1), (0, 1)])),
                               [[(0, 0), (2, 0), (2, 1), (0, 1)]], atol=1e-12)
    triangle = floor_quads(shapely.Polygon([(0, 0), (2, 0), (1, 1.5)]))
    assert len(triangle) == 1 and len(np.unique(triangle[0], axis=0)) == 3  # a repeated vertex
    for bad in (shapely.box(0, 0, 2, 2).difference(shapely.box(0.5, 0.5, 1, 1)),  # a hole
                shapely.Polygon([(0, 0), (1, 1), (1, 0), (0, 1)]), [(0, 0), (1, 0), (1, 1)]):
        with pytest.raises(ValueError, match="Polygon"):
            floor_quads(bad)


def test_doors_and_windows_are_openings_in_the_walls(scenes):
    for s in scenes:
        xyz, inst = s["points"][:, :3].astype(np.float64), s["instance_mask"]
        kind = s["face_kind"][s["point_face"]]
        names = [SCANNET18[k] for k in s["labels"]]
        walls, boxes = s["walls"].astype(np.float64), s["boxes"].astype(np.float64)
        # every door and window box has its opening, every opening belongs to a door or window
        assert sorted(i for i in s["opening_instance"] if i >= 0) == \
            [i for i, n in enumerate(names) if n in ("door", "window")]
        cut = 0.0
        for op, w, i in zip(s["openings"].astype(np.float64), s["opening_wall"], s["opening_instance"]):
            a, t = op[0, :2], op[1, :2] - op[0, :2]
            length = np.linalg.norm(t)
            t /= length
            n = np.array([t[1], -t[0]])  # into the room
            z0, z1 = op[0, 2], op[2, 2]
            np.testing.assert_allclose(op[2:, :2], op[:2, :2])
            np.testing.assert_allclose(op[1, 2], z0)
            np.testing.assert_allclose(op[3, 2], z1)
            cut += length * (z1 - z0)
            # the opening lies on its wall, inside the wall's rectangle
            wa, wb = walls[w, 0, :2], walls[w, 1, :2]
            for p in op[:2, :2]:
                d, r = wb - wa, p - wa
                assert abs(d[0] * r[1] - d[1] * r[0]) / np.linalg.norm(d) < 1e-5
                assert -1e-5 < (p - wa) @ (wb - wa) / np.linalg.norm(wb - wa) < np.linalg.norm(wb - wa) + 1e-5
            assert z0 >= 0 and z1 < s["height"]
            # no wall point in the hole; near its plane only the door's (window's) own points
            rel = xyz[:, :2] - a
            along, off = rel @ t, rel @ n
            hole = ((along > TOL) & (along < length - TOL) & (xyz[:, 2] > z0 + TOL) & (xyz[:, 2] < z1 - TOL)
                    & (np.abs(off) < 0.01))
            assert not np.any(hole & (kind == KIND_WALL)), (s["name"], w)
            assert np.all(inst[hole] == i), (s["name"], np.unique(inst[hole]))
            if i < 0:
                continue
            # the object's box spans its opening and stands on the wall, on the room side
            lo, hi = boxes[i, :3] - boxes[i, 3:] / 2, boxes[i, :3] + boxes[i, 3:] / 2
            assert np.all(op >= lo - 1e-5) and np.all(op <= hi + 1e-5)
            k = int(np.argmax(np.abs(n)))  # walls with openings are axis-aligned
            wall_side = lo[k] if n[k] > 0 else hi[k]
            assert abs(wall_side - a[k]) < 1e-5 and boxes[i, 3 + k] > 0.01
            # casing (frame) on both sides of the opening
            assert np.all(boxes[i, 3 + 1 - k] > length + 0.07)
        # the wall mesh is the wall rectangles less the openings
        wall_area = np.sum(np.linalg.norm(walls[:, 1, :2] - walls[:, 0, :2], axis=1) * s["height"])
        mesh_area = s["mesh"].area_faces[s["face_kind"] == KIND_WALL].sum()
        assert np.isclose(mesh_area, wall_area - cut, rtol=1e-6), (s["name"], mesh_area, wall_area, cut)


def test_wall_quads_follow_the_conventions(scenes):
    for s in scenes:
        walls = s["walls"].astype(np.float64)
        c = s["points"][:, :2].mean(0)
        # [a_bottom, b_bottom, a_top, b_top]: bottoms on the floor, tops straight above them
        np.testing.assert_allclose(walls[:, :2, 2], 0.0)
        np.testing.assert_allclose(walls[:, 2:, 2], s["height"], rtol=1e-6)
        np.testing.assert_allclose(walls[:, 2, :2], walls[:, 0, :2], atol=1e-6)
        np.testing.assert_allclose(walls[:, 3, :2], walls[:, 1, :2], atol=1e-6)
        # walking a -> b the points' centroid is on the right (or on the line)
        d, r = walls[:, 1, :2] - walls[:, 0, :2], c - walls[:, 0, :2]
        assert np.all(d[:, 0] * r[:, 1] - d[:, 1] * r[:, 0] <= 1e-9)
        # the quads are the room's outline: their total length is the polygon's perimeter
        room = shapely.Polygon(s["floor_polygon"])
        assert np.isclose(np.linalg.norm(d, axis=1).sum(), room.length, rtol=1e-5)
        # rectilinear apart from at most one slanted wall
        axis = np.minimum(np.abs(d[:, 0]), np.abs(d[:, 1])) < 1e-5
        assert (~axis).sum() <= 1


def test_sizes_and_placement_are_plausible(scenes):
    for s in scenes:
        room = shapely.Polygon(s["floor_polygon"])
        x0, y0, x1, y1 = room.bounds
        assert 3.0 - 1e-6 <= max(x1 - x0, y1 - y0) <= 10.0 and min(x1 - x0, y1 - y0) >= 2.0 - 1e-6
        assert 2.4 <= s["height"] <= 3.2
        lo, hi = s["boxes"][:, :3] - s["boxes"][:, 3:] / 2, s["boxes"][:, :3] + s["boxes"][:, 3:] / 2
        assert np.all(lo[:, 2] >= -1e-6) and np.all(hi[:, 2] <= s["height"])
        assert np.all(s["boxes"][:, 3:] >= 0.02) and np.all(s["boxes"][:, 3:] <= 3.1)
        footprints = shapely.box(lo[:, 0], lo[:, 1], hi[:, 0], hi[:, 1])
        assert np.all(shapely.contains(room.buffer(1e-3), footprints))
        # no two boxes intersect
        for i in range(len(lo)):
            overlap = np.all((lo[i] < hi - 1e-6) & (hi[i] > lo + 1e-6), axis=1)
            assert overlap.sum() == 1
        names = [SCANNET18[k] for k in s["labels"]]
        assert "door" in names
        for name, box in zip(names, s["boxes"]):
            if name == "bed":
                assert 1.9 <= max(box[3], box[4]) <= 2.25 and 0.9 <= box[5] <= 1.25
            if name == "chair":
                assert 0.7 <= box[5] <= 1.0
            if name in ("table", "desk"):
                assert 0.69 <= box[5] <= 0.79
            if name == "door":  # casing and leaf: closed (thin) or open by 90 degrees (deep)
                assert 2.04 <= box[5] <= 2.24 and (min(box[3], box[4]) <= 0.046
                                                   or 0.78 <= min(box[3], box[4]) <= 1.0)
            if name == "window":  # frame and sill board, 0.73-1.0 m above the floor
                assert 0.7 <= box[2] - box[5] / 2 <= 1.0 and min(box[3], box[4]) <= 0.18 + 1e-6


def test_reproducible_and_knobs():
    a = generate_scene(11, max_points=5000)
    b = generate_scene(11, max_points=5000)
    c = generate_scene(12, max_points=5000)
    for key in ("points", "boxes", "labels", "walls", "instance_mask"):
        np.testing.assert_array_equal(a[key], b[key])
    assert a["points"].shape != c["points"].shape or not np.array_equal(a["points"], c["points"])
    assert 4500 < len(a["points"]) <= 5000  # the cap, less the points of barely seen objects
    coarse = generate_scene(11, points_spacing=0.1, max_points=10**6, noise=0.0)
    cells = np.floor(coarse["points"][:, :3] / 0.1).astype(np.int64)
    # without noise, at most one point per 10 cm cell (up to float32 rounding of the cell border)
    assert len(np.unique(cells, axis=0)) >= 0.999 * len(cells)
    bare = generate_scene(11, with_points=False)
    np.testing.assert_array_equal(bare["floor_polygon"], a["floor_polygon"])
    assert len(bare["points"]) == 0 and len(bare["boxes"]) >= len(a["boxes"])
    with pytest.raises(ValueError, match="shape"):
        generate_scene(0, shape="O")
    with pytest.raises(ValueError, match="room_type"):
        generate_scene(0, room_type="garage")


def test_trajectory_walks_the_room(scenes):
    s = scenes[3]
    poses = trajectory(s, 30, seed=5)
    assert poses.shape == (30, 4, 4) and poses.dtype == np.float32
    R = poses[:, :3, :3].astype(np.float64)
    np.testing.assert_allclose(R.transpose(0, 2, 1) @ R, np.broadcast_to(np.eye(3), R.shape), atol=1e-5)
    np.testing.assert_allclose(np.linalg.det(R), 1.0, atol=1e-5)
    np.testing.assert_allclose(poses[:, 3], np.broadcast_to([0, 0, 0, 1], (30, 4)))
    eye = poses[:, :3, 3]
    assert np.all(np.abs(eye[:, 2] - 1.5) < 0.1)
    room = shapely.Polygon(s["floor_polygon"]).buffer(-0.15)
    assert shapely.contains_xy(room, eye[:, 0], eye[:, 1]).all()
    # no roll (camera x horizontal), image y points down, looking somewhat down
    assert np.all(np.abs(R[:, 2, 0]) < 1e-6) and np.all(R[:, 2, 1] < 0) and np.all(R[:, 2, 2] < 0.1)
    # it walks: the path is longer than a metre and the camera turns
    assert np.linalg.norm(np.diff(eye[:, :2], axis=0), axis=1).sum() > 1.0
    assert np.ptp(np.arctan2(R[:, 1, 2], R[:, 0, 2])) > 0.5
    np.testing.assert_array_equal(poses, trajectory(s, 30, seed=5))


def _through_openings(scene, eye, dirs):
    """Rays eye [3] + s dirs [R,3] (s > 0) that pass through one of the scene's openings -> bool [R]."""
    out = np.zeros(len(dirs), bool)
    for op in scene["openings"].astype(np.float64):
        a, t = op[0], op[1] - op[0]
        length = np.linalg.norm(t)
        t /= length
        n = np.array([t[1], -t[0], 0.0])
        with np.errstate(divide="ignore", invalid="ignore"):
            s = ((a - eye) @ n) / (dirs @ n)
        hit = eye + s[:, None] * dirs
        along = (hit - a) @ t
        out |= ((s > 0) & (along >= -1e-3) & (along <= length + 1e-3)
                & (hit[:, 2] >= op[0, 2] - 1e-3) & (hit[:, 2] <= op[2, 2] + 1e-3))
    return out


def test_rendered_frames_project_back_onto_the_scene(scenes):
    s = scenes[1]
    poses = trajectory(s, 3, seed=2)
    K = SCANNET_K / 8.0
    K[2, 2] = 1.0
    # and a camera 1 m in front of a window, looking at it level (a third of the way across)
    names = [SCANNET18[s["labels"][i]] if i >= 0 else "" for i in s["opening_instance"]]
    w = names.index("window")
    op = s["openings"][w].astype(np.float64)
    t = (op[1, :2] - op[0, :2]) / np.linalg.norm(op[1, :2] - op[0, :2])
    target = np.r_[op[0, :2] + (op[1, :2] - op[0, :2]) / 3, (op[0, 2] + op[2, 2]) / 2]
    eye = target + np.r_[t[1], -t[0], 0.0]
    poses = np.concatenate([poses, look_pose(eye, np.arctan2(t[0], -t[1]), 0.0)[None].astype(np.float32)])
    frames = render_frames(s, poses, K=K, size=(80, 60))
    assert frames["depth"].shape == (4, 60, 80) and frames["color"].shape == (4, 60, 80, 3)
    room = shapely.Polygon(s["floor_polygon"]).buffer(1e-3)
    mesh = s["mesh"]
    for depth, face, color, pose in zip(frames["depth"], frames["face_id"], frames["color"],
                                        poses.astype(np.float64)):
        v, u = np.nonzero(depth > 0)
        z = depth[v, u]
        cam = np.stack([(u - K[0, 2]) / K[0, 0] * z, (v - K[1, 2]) / K[1, 1] * z, z], 1)
        world = cam @ pose[:3, :3].T + pose[:3, 3]
        assert shapely.contains_xy(room, world[:, 0], world[:, 1]).all()
        assert world[:, 2].min() > -1e-3 and world[:, 2].max() < s["height"] + 1e-3
        normal, tri = mesh.face_normals[face[v, u]], mesh.triangles[face[v, u]]
        np.testing.assert_array_less(np.abs(np.einsum("ij,ij->i", world - tri[:, 0], normal)), 1e-3)
        # the camera sees the front of every surface it hits
        assert np.all(np.einsum("ij,ij->i", world - pose[:3, 3], normal) < 1e-6)
        # a pixel without depth looks outside through a door or window, and shows the outside colour
        v, u = np.nonzero(depth == 0)
        assert np.all(face[v, u] == -1) and np.all(color[v, u] == OUTSIDE_COLOR)
        rays = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones(len(u))], 1)
        rays = rays @ pose[:3, :3].T
        assert _through_openings(s, pose[:3, 3], rays).all()
    # through the window: the outside, around the image centre
    centre = frames["depth"][-1, 25:35, 35:45]
    assert np.all(centre == 0) and (frames["depth"][-1] == 0).mean() > 0.1


def test_tree_round_trip(scenes, tmp_path):
    written = scenes[:2]
    path = write_scannet_tree(written, str(tmp_path), split="val", with_frames=2, frame_seed=3)
    assert os.path.basename(path) == "synthetic_infos_val.pkl"
    back = _read_tree(tmp_path, "val")
    assert [b["name"] for b in back] == [s["name"] for s in written]
    for s, b in zip(written, back):
        for key in ("points", "boxes", "labels", "walls", "horizontal"):
            np.testing.assert_array_equal(b[key], s[key], err_msg=key)
        assert b["n_quads_eval"] == s["n_quads_eval"] and b["classes"] == SCANNET18
        np.testing.assert_array_equal(b["axis_align_matrix"], np.eye(4))
        # ScanNet conventions in the files: instance ids from 1 (0 = structure), raw nyu40 ids
        np.testing.assert_array_equal(b["instance_mask"], s["instance_mask"] + 1)
        np.testing.assert_array_equal(b["semantic_mask"], np.where(s["semantic_mask"] < 0, 18, s["semantic_mask"]))
        sem = np.fromfile(tmp_path / "semantic_mask" / f"{s['name']}.bin", np.int64)
        kind = s["face_kind"][s["point_face"]]
        assert np.all(sem[kind == KIND_WALL] == 1) and np.all(sem[kind == KIND_FLOOR] == 2)
        assert np.all(sem[kind == KIND_CEILING] == 22)
        # frames: pose, intrinsics and depth in mm as rendered
        folder = b["frames_dir"]
        poses = trajectory(s, 2, seed=3)
        frames = render_frames(s, poses)
        np.testing.assert_allclose(np.loadtxt(os.path.join(folder, "intrinsic.txt"))[:3, :3], SCANNET_K)
        for i in range(2):
            np.testing.assert_allclose(np.loadtxt(os.path.join(folder, f"{i}.txt")), poses[i], atol=1e-7)
            depth = cv2.imread(os.path.join(folder, f"{i}.png"), cv2.IMREAD_UNCHANGED)
            assert depth.dtype == np.uint16 and depth.shape == (480, 640)
            assert np.abs(depth / 1000.0 - frames["depth"][i]).max() <= 0.0005 + 1e-7
            color = cv2.imread(os.path.join(folder, f"{i}.jpg"))[:, :, ::-1]
            assert np.abs(color.astype(float) - frames["color"][i]).mean() < 6  # jpeg


def test_ensure_synthetic_tree(tmp_path):
    splits = {"train": (2, 40), "val": (1, 1000)}
    ensure_synthetic_tree(str(tmp_path), splits, max_points=2000, progress=False)
    train, val = _read_tree(tmp_path, "train"), _read_tree(tmp_path, "val")
    assert [s["name"] for s in train] == ["synthetic000040", "synthetic000041"]
    assert [s["name"] for s in val] == ["synthetic001000"]
    np.testing.assert_array_equal(train[1]["points"], generate_scene(41, max_points=2000)["points"])
    # a second call finds the trees and writes nothing
    stamp = os.path.getmtime(tmp_path / "synthetic_infos_train.pkl")
    ensure_synthetic_tree(str(tmp_path), splits, max_points=2000, progress=False)
    assert os.path.getmtime(tmp_path / "synthetic_infos_train.pkl") == stamp


def test_ensure_synthetic_tree_workers_that_cannot_start_are_an_error(tmp_path):
    """Spawned workers re-import the caller's main script; one read from stdin cannot be: a clear
    error, not a pool that waits forever for workers that keep dying."""
    script = ("from tun3d.data.synthetic import ensure_synthetic_tree\n"
              f"ensure_synthetic_tree({str(tmp_path)!r}, {{'train': (2, 0)}}, max_points=2000, progress=False, workers=2)\n")
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    done = subprocess.run([sys.executable, "-"], input=script, capture_output=True, text=True, timeout=120,
                          cwd=root, env={**os.environ, "PYTHONPATH": root})
    assert done.returncode != 0
    assert "died while starting" in done.stderr and "workers=1" in done.stderr


def test_generating_processes_run_one_blas_thread():
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor
    from threadpoolctl import threadpool_info
    from tun3d.data.synthetic import writer
    with ProcessPoolExecutor(1, mp_context=multiprocessing.get_context("spawn"),
                             initializer=writer._generation_process_init) as pool:
        pool.submit(np.zeros, 1).result(timeout=120)  # numpy, hence its BLAS, loaded in the process
        pools = pool.submit(threadpool_info).result(timeout=120)
    threads = [p["num_threads"] for p in pools if p["user_api"] == "blas"]
    assert threads and all(n == 1 for n in threads), pools


def test_cli(tmp_path, capsys):
    with pytest.raises(SystemExit) as done:
        cli_main(["--help"])
    assert done.value.code == 0
    help_text = capsys.readouterr().out
    assert "--frames" in help_text and "posed_images" in help_text and "--seed" in help_text
    out = tmp_path / "tree"
    cli_main(["--out", str(out), "--scenes", "1", "--seed", "7", "--frames", "1", "--max-points", "3000"])
    assert "wrote 1 scenes" in capsys.readouterr().out
    scene = _read_tree(out, "train")[0]
    ref = generate_scene(7, max_points=3000)
    np.testing.assert_array_equal(scene["points"], ref["points"])
    assert sorted(os.listdir(out / "posed_images" / ref["name"])) == ["0.jpg", "0.png", "0.txt", "intrinsic.txt"]
    for bad, phrase in ((["--scenes", "0"], "--scenes must be >= 1"), (["--max-points", "0"], "--max-points"),
                        (["--points-spacing", "0"], "--points-spacing must be a positive")):
        with pytest.raises(SystemExit):
            cli_main(["--out", str(out), *bad])
        assert phrase in capsys.readouterr().err


def test_cli_module_runs():
    """`python -m tun3d.data.synthetic` is wired to main()."""
    run = subprocess.run([sys.executable, "-m", "tun3d.data.synthetic", "--help"], cwd=REPO,
                         env=dict(os.environ, PYTHONPATH=REPO), capture_output=True, text=True)
    assert run.returncode == 0 and "usage: python -m tun3d.data.synthetic" in run.stdout

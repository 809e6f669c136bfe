"""tun3d.recon.rgbd: posed_images I/O, TSDF fusion to points, frame selection, video sampling."""
import os

import cv2
import numpy as np
import pytest
import torch

from test_tsdf import K240, H, W, VOXEL, render, surface_distance, views
from tun3d.recon.rgbd import (RGBDFrame, frames_from_arrays, fuse_rgbd, read_posed_images, sample_video,
                              select_frames, sharpness)


def write_folder(folder, colors, depths, poses, K, depth_K=None):
    """A posed_images folder written by hand: <i>.jpg, <i>.png (uint16 mm), <i>.txt, intrinsic.txt."""
    os.makedirs(folder, exist_ok=True)
    K4 = np.eye(4)
    K4[:3, :3] = K
    np.savetxt(os.path.join(folder, "intrinsic.txt"), K4)
    if depth_K is not None:
        np.savetxt(os.path.join(folder, "intrinsic_depth.txt"), depth_K)
    for i, (c, d, p) in enumerate(zip(colors, depths, poses)):
        cv2.imwrite(os.path.join(folder, f"{i}.jpg"), c[:, :, ::-1].copy(), [cv2.IMWRITE_JPEG_QUALITY, 98])
        cv2.imwrite(os.path.join(folder, f"{i}.png"), np.round(d * 1000).astype(np.uint16))
        np.savetxt(os.path.join(folder, f"{i}.txt"), p)


def sphere_frames():
    poses = views("sphere")
    rendered = [render("sphere", p, K240, H, W) for p in poses]
    return [d for d, _ in rendered], [c for _, c in rendered], poses


def test_select_frames():
    assert select_frames(10, 4).tolist() == [0, 3, 6, 9]
    assert select_frames(3, 5).tolist() == [0, 0, 1, 1, 2]
    got = select_frames(1234, 45)
    assert got.dtype == np.int64 and len(got) == 45 and got[0] == 0 and got[-1] == 1233
    assert np.array_equal(got, np.linspace(0, 1233, 45).astype(int))
    with pytest.raises(ValueError):
        select_frames(0, 45)


def test_read_posed_images_round_trip(tmp_path):
    depths, colors, poses = sphere_frames()
    poses = [p.copy() for p in poses]
    poses[2][0, 0] = -np.inf  # ScanNet marks lost tracking like this: the frame is dropped
    write_folder(tmp_path / "scene", colors, depths, poses, K240)
    (tmp_path / "scene" / "7.jpg").write_bytes(b"")  # a colour image without depth/pose is ignored
    frames = read_posed_images(str(tmp_path / "scene"))
    assert [f.name for f in frames] == ["0", "1", "3", "4", "5"]
    for f in frames:
        i = int(f.name)
        assert f.depth.dtype == np.float32 and f.depth.shape == (H, W)
        np.testing.assert_allclose(f.depth, np.round(depths[i] * 1000) / 1000, atol=1e-6)
        assert f.color.dtype == np.uint8 and f.color.shape == (H, W, 3)
        assert np.abs(f.color.astype(int) - colors[i]).mean() < 2  # JPEG
        np.testing.assert_allclose(f.K, K240, atol=1e-12)
        np.testing.assert_allclose(f.cam2world, poses[i], atol=1e-12)
    picked = read_posed_images(str(tmp_path / "scene"), n=3)
    assert [f.name for f in picked] == ["0", "3", "5"]  # linspace over the 5 valid frames
    assert len(read_posed_images(str(tmp_path / "scene"), n=45)) == 45


def test_read_posed_images_colour_larger_than_depth(tmp_path):
    depths, colors, poses = sphere_frames()
    big = [cv2.resize(c, (2 * W, 2 * H), interpolation=cv2.INTER_NEAREST) for c in colors]
    K_big = K240.copy()
    K_big[:2] *= 2
    K_big[:2, 2] += 0.5  # pixel centres: u_big = 2 u + 0.5
    write_folder(tmp_path / "a", big[:2], depths[:2], poses[:2], K_big)
    frames = read_posed_images(str(tmp_path / "a"))
    np.testing.assert_allclose(frames[0].K, K240, atol=1e-12)
    assert frames[0].color.shape == (H, W, 3)
    assert np.abs(frames[0].color.astype(int) - colors[0]).mean() < 2
    depth_K = K240 + np.diag([1.0, 2.0, 0.0])
    write_folder(tmp_path / "b", big[:2], depths[:2], poses[:2], K_big, depth_K=depth_K)
    np.testing.assert_allclose(read_posed_images(str(tmp_path / "b"))[1].K, depth_K)


def test_read_posed_images_errors(tmp_path):
    with pytest.raises(FileNotFoundError):
        read_posed_images(str(tmp_path / "missing"))
    os.makedirs(tmp_path / "empty")
    with pytest.raises(FileNotFoundError, match="intrinsic"):
        read_posed_images(str(tmp_path / "empty"))
    np.savetxt(tmp_path / "empty" / "intrinsic.txt", np.eye(4))
    with pytest.raises(FileNotFoundError, match="frames"):
        read_posed_images(str(tmp_path / "empty"))
    depths, colors, poses = sphere_frames()
    write_folder(tmp_path / "bad", colors[:1], depths[:1], [np.eye(3)], K240)
    with pytest.raises(ValueError, match="4x4"):
        read_posed_images(str(tmp_path / "bad"))
    write_folder(tmp_path / "lost", colors[:1], depths[:1], [np.full((4, 4), np.nan)], K240)
    with pytest.raises(ValueError, match="finite"):
        read_posed_images(str(tmp_path / "lost"))


def test_fuse_rgbd_points_and_axis_align(device):
    depths, colors, poses = sphere_frames()
    frames = frames_from_arrays(np.stack(depths), np.stack(colors), K240, np.stack(poses))
    points = fuse_rgbd(frames, device=device)
    assert points.dtype == np.float32 and points.shape[1] == 6 and len(points) > 1000
    err = surface_distance("sphere", points[:, :3].astype(np.float64))
    assert np.percentile(err, 95) < VOXEL / 2
    assert points[:, 3:].min() >= 0 and points[:, 3:].max() <= 255
    assert np.array_equal(points[:, 3:], np.round(points[:, 3:]))  # uint8 colours as floats
    a = np.deg2rad(30.0)
    align = np.array([[np.cos(a), -np.sin(a), 0, 1.0], [np.sin(a), np.cos(a), 0, -2.0],
                      [0, 0, 1, 0.5], [0, 0, 0, 1]])
    aligned = fuse_rgbd(frames, device=device, axis_align=align)
    expect = points[:, :3].astype(np.float64) @ align[:3, :3].T + align[:3, 3]
    np.testing.assert_allclose(aligned[:, :3], expect, atol=1e-5)
    np.testing.assert_array_equal(aligned[:, 3:], points[:, 3:])
    with pytest.raises(ValueError, match="axis_align"):
        fuse_rgbd(frames, axis_align=np.eye(3))
    with pytest.raises(ValueError, match="at least one"):
        fuse_rgbd([])


def test_frames_from_arrays_checks():
    depths, colors, poses = sphere_frames()
    d, c, p = np.stack(depths), np.stack(colors), np.stack(poses)
    p_lost = p.copy()
    p_lost[1] = np.nan
    frames = frames_from_arrays(d, c, np.stack([K240] * len(d)), p_lost)
    assert [f.name for f in frames] == ["0", "2", "3", "4", "5"] and isinstance(frames[0], RGBDFrame)
    with pytest.raises(ValueError, match="depths"):
        frames_from_arrays(d[0], c, K240, p)
    with pytest.raises(ValueError, match="colors"):
        frames_from_arrays(d, c.astype(np.float32), K240, p)
    with pytest.raises(ValueError, match="K"):
        frames_from_arrays(d, c, np.eye(4), p)
    with pytest.raises(ValueError, match="cam2world"):
        frames_from_arrays(d, c, K240, p[:2])


def _pattern(i, h=96, w=128):
    """A sharp, frame-dependent checkerboard (RGB uint8)."""
    yy, xx = np.mgrid[0:h, 0:w]
    board = (((xx + 3 * i) // 8 + yy // 8) % 2 * 200 + 30).astype(np.uint8)
    return np.stack([board, np.roll(board, i, 1), 255 - board], -1)


def test_sample_video(tmp_path):
    path = str(tmp_path / "walk.avi")
    n_frames = 40
    blurred = {13, 14, 15, 20}
    writer = cv2.VideoWriter(path, cv2.VideoWriter_fourcc(*"MJPG"), 10, (128, 96))
    for i in range(n_frames):
        img = _pattern(i)
        if i in blurred:
            img = cv2.GaussianBlur(img, (0, 0), 4.0)
        writer.write(img[:, :, ::-1].copy())
    writer.release()
    decoded = []
    cap = cv2.VideoCapture(path)
    while True:
        ok, bgr = cap.read()
        if not ok:
            break
        decoded.append(bgr[:, :, ::-1].copy())
    assert len(decoded) == n_frames
    scores = np.array([sharpness(f) for f in decoded])
    threshold = (scores[sorted(blurred)].max() + np.delete(scores, sorted(blurred)).min()) / 2

    targets = select_frames(n_frames, 6)  # [0, 7, 15, 23, 31, 39]
    idx, images = sample_video(path, n=6, blur_threshold=threshold)
    assert targets.tolist() == [0, 7, 15, 23, 31, 39]
    # 15 is blurred; its window is [11, 19): 13, 14 are blurred too, the sharpest is found by score
    window = np.arange(11, 19)
    best = window[np.argmax(np.where(np.isin(window, list(blurred)), -1, scores[window]))]
    assert idx.tolist() == [0, 7, int(best), 23, 31, 39]
    assert best not in blurred
    for i, img in zip(idx, images):
        assert img.dtype == np.uint8 and np.array_equal(img, decoded[i])
    idx_all, _ = sample_video(path, n=6, blur_threshold=None)
    assert idx_all.tolist() == targets.tolist()
    idx_many, images_many = sample_video(path, n=100, blur_threshold=None)
    assert idx_many.tolist() == list(range(n_frames)) and len(images_many) == n_frames
    with pytest.raises(FileNotFoundError):
        sample_video(str(tmp_path / "none.avi"))
    (tmp_path / "junk.avi").write_bytes(b"not a video")
    with pytest.raises(ValueError):
        sample_video(str(tmp_path / "junk.avi"))


def _point_mesh_distance(points, vertices, faces):
    """Exact distance [P] from points [P,3] to a triangle mesh (vertices [V,3], faces [F,3]).

    Candidate triangles per point: those whose bounding sphere (centroid, circumradius bound) can
    be closer than the point's nearest vertex, which is an upper bound on the distance.
    """
    from scipy.spatial import cKDTree

    points = np.asarray(points, np.float64)
    tri = np.asarray(vertices, np.float64)[np.asarray(faces)]
    centroid = tri.mean(1)
    radius = np.linalg.norm(tri - centroid[:, None], axis=2).max(1)
    bound = cKDTree(vertices).query(points)[0]
    lists = cKDTree(centroid).query_ball_point(points, bound + radius.max())
    pi = np.repeat(np.arange(len(points)), [len(x) for x in lists])
    fi = np.concatenate([np.asarray(x, np.int64) for x in lists])
    p = torch.from_numpy(points[pi])
    a, b, c = (torch.from_numpy(tri[fi, k]) for k in range(3))
    n = torch.linalg.cross(b - a, c - a)
    nn = (n * n).sum(1)

    def side(s0, s1):  # p is left of the edge s0 -> s1, seen along the normal
        return (torch.linalg.cross(s1 - s0, p - s0) * n).sum(1) >= 0

    def seg(s0, s1):
        d = s1 - s0
        t = (((p - s0) * d).sum(1) / (d * d).sum(1).clamp_min(1e-30)).clamp(0, 1)
        return (p - (s0 + t[:, None] * d)).norm(dim=1)

    inside = side(a, b) & side(b, c) & side(c, a) & (nn > 0)
    plane = ((p - a) * n).sum(1).abs() / nn.clamp_min(1e-30).sqrt()
    edge = torch.minimum(torch.minimum(seg(a, b), seg(b, c)), seg(c, a))
    dist = torch.where(inside, plane, edge)
    out = torch.full((len(points),), float("inf"), dtype=torch.float64)
    return out.scatter_reduce(0, torch.from_numpy(pi), dist, "amin").numpy()


def test_point_mesh_distance_reference():
    vertices = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [5, 5, 5], [6, 5, 5], [5, 6, 5]], float)
    faces = np.array([[0, 1, 2], [3, 4, 5]])
    pts = np.array([[0.2, 0.2, 0.5], [2, 0, 0], [-1, -1, 0], [0.6, 0.6, 0], [0.1, 0.1, -0.3],
                    [5.2, 5.2, 4.0]])
    expect = [0.5, 1.0, np.sqrt(2), np.sqrt(0.02), 0.3, 1.0]
    np.testing.assert_allclose(_point_mesh_distance(pts, vertices, faces), expect, atol=1e-12)
    # against brute force over all triangles of a random mesh
    rng = np.random.default_rng(0)
    v = rng.uniform(-1, 1, (60, 3))
    f = rng.integers(0, 60, (40, 3))
    q = rng.uniform(-1.5, 1.5, (50, 3))
    brute = np.min([_point_mesh_distance(q, v, f[i:i + 1]) for i in range(len(f))], axis=0)
    np.testing.assert_allclose(_point_mesh_distance(q, v, f), brute, atol=1e-12)


def test_synthetic_room_end_to_end(tmp_path):
    """Render a synthetic room, write posed_images, read them back, fuse: chamfer to the mesh < 2 cm."""
    from scipy.spatial import cKDTree

    from kernels import RayCaster
    from tun3d.data.synthetic import SCANNET_K, generate_scene, trajectory

    scene = generate_scene(3, with_points=False)
    mesh = scene["mesh"]
    poses = trajectory(scene, 16, seed=1)
    K = SCANNET_K.copy()
    K[:2] /= 2
    K[:2, 2] = (SCANNET_K[:2, 2] + 0.5) / 2 - 0.5  # 320x240
    caster = RayCaster(np.asarray(mesh.vertices, np.float32), np.asarray(mesh.faces, np.int32),
                       np.asarray(mesh.visual.face_colors[:, :3]))
    depths, colors = [], []
    for pose in poses:
        frame = caster.render(K, pose, 320, 240, 10.0)
        depths.append(frame["depth"].numpy())
        colors.append(frame["color"].numpy())
    write_folder(tmp_path / "room", colors, depths, poses, K)
    frames = read_posed_images(str(tmp_path / "room"))
    assert len(frames) == len(poses)
    points = fuse_rgbd(frames)
    assert len(points) > 5000

    rng = np.random.default_rng(0)
    sample = points[rng.choice(len(points), 1500, replace=False), :3]
    accuracy = _point_mesh_distance(sample, mesh.vertices, mesh.faces).mean()
    # completeness over the surface the frames saw within depth_trunc: back-projected pixels
    seen = []
    for f in frames:
        rows, cols = np.nonzero((f.depth > 0) & (f.depth <= 3.0))
        pick = rng.choice(len(rows), 100, replace=False)
        r, c, d = rows[pick], cols[pick], depths[int(f.name)][rows[pick], cols[pick]]
        cam = np.stack([(c - K[0, 2]) / K[0, 0] * d, (r - K[1, 2]) / K[1, 1] * d, d], 1)
        seen.append(cam @ f.cam2world[:3, :3].T + f.cam2world[:3, 3])
    completeness = cKDTree(points[:, :3]).query(np.concatenate(seen))[0].mean()
    chamfer = (accuracy + completeness) / 2
    assert chamfer < 0.02, (accuracy, completeness)

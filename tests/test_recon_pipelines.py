"""Image pipelines: automatic gravity/Manhattan/floor/scale alignment, GT metric frames, posed and
unposed point clouds (an oracle in place of the network for geometry, the tiny model for plumbing)."""
import math

import numpy as np
import pytest
import torch
from scipy.spatial import cKDTree

from tun3d.recon import pipelines as P
from tun3d.recon.align import align_poses
from tun3d.recon.dust3r import DUSt3R

from test_align import BOXES, ROOM, _predictions, _scene  # synthetic room, analytic depth

pytestmark = pytest.mark.usefixtures("one_thread")


SIZE = (5.0, 4.0, 2.7)


def _room_cloud(rng, n=40000, noise=0.004):
    """Points on the floor, ceiling, 4 walls of a 5 x 4 x 2.7 room and 4 boxes on the floor."""
    L, Wd, Ht = SIZE
    faces = [  # (origin, u, v) rectangles
        ((0, 0, 0), (L, 0, 0), (0, Wd, 0)), ((0, 0, Ht), (L, 0, 0), (0, Wd, 0)),
        ((0, 0, 0), (L, 0, 0), (0, 0, Ht)), ((0, Wd, 0), (L, 0, 0), (0, 0, Ht)),
        ((0, 0, 0), (0, Wd, 0), (0, 0, Ht)), ((L, 0, 0), (0, Wd, 0), (0, 0, Ht))]
    for (x0, y0), (x1, y1), top in [((0.5, 0.5), (1.5, 1.3), 0.8), ((3.0, 0.3), (4.6, 0.9), 0.45),
                                    ((2.0, 2.5), (3.0, 3.5), 0.75), ((0.3, 3.0), (0.9, 3.8), 1.9)]:
        faces += [((x0, y0, top), (x1 - x0, 0, 0), (0, y1 - y0, 0)),
                  ((x0, y0, 0), (x1 - x0, 0, 0), (0, 0, top)),
                  ((x0, y1, 0), (x1 - x0, 0, 0), (0, 0, top)),
                  ((x0, y0, 0), (0, y1 - y0, 0), (0, 0, top)),
                  ((x1, y0, 0), (0, y1 - y0, 0), (0, 0, top))]
    faces = [tuple(np.array(a, float) for a in f) for f in faces]
    area = np.array([np.linalg.norm(np.cross(u, v)) for _, u, v in faces])
    which = rng.choice(len(faces), n, p=area / area.sum())
    st = rng.random((n, 2))
    o = np.stack([faces[k][0] for k in which])
    u = np.stack([faces[k][1] for k in which])
    v = np.stack([faces[k][2] for k in which])
    pts = o + st[:, :1] * u + st[:, 1:] * v
    return pts + rng.normal(0, noise, pts.shape)


def _random_similarity(rng, tilt_deg=20.0, scale=0.37):
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    a = math.radians(tilt_deg)
    K = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    R = np.eye(3) + math.sin(a) * K + (1 - math.cos(a)) * K @ K
    yaw = math.radians(37.0)
    Rz = np.array([[math.cos(yaw), -math.sin(yaw), 0], [math.sin(yaw), math.cos(yaw), 0], [0, 0, 1]])
    M = np.eye(4)
    M[:3, :3] = scale * R @ Rz
    M[:3, 3] = [1.3, -0.7, 2.1]
    return M


def _check_recovered(T, M, true_scale_ratio, tol_scale=0.01):
    """T @ M (room -> seen -> recovered) must be s * Rz(k * 90 deg) with an xy shift and no z shift
    (the floor stays at 0); s is the expected overall scale (1 when the metric scale is found)."""
    A = T @ M
    s = np.cbrt(np.linalg.det(A[:3, :3]))
    assert abs(s / true_scale_ratio - 1) < tol_scale, s
    R = A[:3, :3] / s
    # z maps to z (gravity) within 0.5 degrees
    assert math.degrees(math.acos(min(1.0, R[2, 2]))) < 0.5
    # yaw is a multiple of 90 degrees within 0.5 degrees
    yaw = math.degrees(math.atan2(R[1, 0], R[0, 0]))
    assert abs((yaw + 45) % 90 - 45) < 0.5, yaw
    assert abs(A[2, 3]) < 0.01  # the floor (z = 0 in the room) is at z = 0


def _cameras(rng, k=6, height=1.5):
    out = []
    for i in range(k):
        eye = np.array([1 + 0.5 * i, 1.5 + 0.2 * rng.normal(), height + 0.05 * rng.normal()])
        yaw, pitch = rng.uniform(0, 2 * math.pi), math.radians(rng.uniform(-20, 10))
        fwd = np.array([math.cos(yaw) * math.cos(pitch), math.sin(yaw) * math.cos(pitch),
                        math.sin(pitch)])
        x = np.cross(fwd, [0, 0, 1.0])
        x /= np.linalg.norm(x)
        c2w = np.eye(4)
        c2w[:3, :3] = np.stack([x, np.cross(fwd, x), fwd], 1)
        c2w[:3, 3] = eye
        out.append(c2w)
    return np.stack(out)


def test_auto_align_with_cameras_camera_height_prior():
    rng = np.random.default_rng(0)
    pts, cams = _room_cloud(rng), _cameras(rng)
    M = _random_similarity(rng)
    seen = pts @ M[:3, :3].T + M[:3, 3]
    cams_seen = M @ cams
    cams_seen[:, :3, :3] /= 0.37
    med_h = float(np.median(cams[:, 2, 3]))
    T, info = P.auto_align(seen, cams_seen, camera_height=med_h)
    _check_recovered(T, M, 1.0)
    out = seen @ T[:3, :3].T + T[:3, 3]
    assert abs(np.percentile(out[:, 2], 50) - np.percentile(pts[:, 2], 50)) < 0.02
    assert info["ceiling"] is not None


def test_auto_align_without_cameras_ceiling_prior_and_user_scale():
    rng = np.random.default_rng(1)
    pts = _room_cloud(rng)
    M = _random_similarity(rng, tilt_deg=35.0, scale=2.2)
    seen = pts @ M[:3, :3].T + M[:3, 3]
    T, info = P.auto_align(seen, scale_prior="ceiling_height", ceiling_height=2.7)
    _check_recovered(T, M, 1.0)
    T, _ = P.auto_align(seen, scale=1 / 2.2)
    _check_recovered(T, M, 1.0, tol_scale=1e-9)
    T, _ = P.auto_align(seen, scale_prior="none")
    _check_recovered(T, M, 2.2, tol_scale=1e-9)
    with pytest.raises(ValueError, match="needs cam2world"):
        P.auto_align(seen)
    with pytest.raises(ValueError, match=">= 100"):
        P.auto_align(seen[:10])


def _oracle_scene(h=32, w=48, f=30.0):
    poses, depth = _scene(n=5, h=h, w=w, f=f)
    pred = _predictions(poses, depth, noise=0.002, outliers=0.0, f=f)
    rng = np.random.default_rng(7)
    images = [rng.integers(0, 256, (h, w, 3), dtype=np.uint8) for _ in poses]
    return poses, depth, pred, images


def _dist_to_room(x):
    """Distance of points [N,3] to the room's walls/floor/ceiling or the boxes' surfaces."""
    lo, hi = ROOM
    d = np.minimum(np.abs(x - lo), np.abs(x - hi)).min(1)
    for blo, bhi in BOXES:
        q = np.maximum(np.maximum(blo - x, x - bhi), 0)  # outside distance
        inside = np.minimum(x - blo, bhi - x).min(1)
        db = np.where((q > 0).any(1), np.linalg.norm(q, axis=1), np.abs(inside))
        d = np.minimum(d, db)
    return d


@pytest.fixture
def oracle(monkeypatch):
    poses, depth, pred, images = _oracle_scene()
    monkeypatch.setattr(P, "infer_pairs", lambda *a, **k: pred)
    return poses, depth, images


def test_posed_points_oracle(oracle):
    poses, _, images = oracle
    torch.manual_seed(0)
    model = DUSt3R.small()
    pts = P.posed_points(images, poses, model, size=48, niter=50, device="cpu")
    assert pts.dtype == np.float32 and pts.shape[1] == 6
    # every 2 cm voxel once, points on the true surfaces, colours from the images
    coords = np.floor(pts[:, :3] / 0.02).astype(np.int64)
    assert len(np.unique(coords, axis=0)) == len(pts)
    assert np.median(_dist_to_room(pts[:, :3].astype(np.float64))) < 0.02
    assert pts[:, 3:].min() >= 0 and pts[:, 3:].max() <= 255
    # equals the plain reference: confident points of the aligned scene, voxel means
    scene = P.scene_from_images(images, model, cam2world=poses, size=48, niter=50, device="cpu")
    keep = scene["conf"] > 4.0
    raw = np.concatenate([scene["pts3d"][keep], scene["rgb"][keep]], 1)
    key = np.floor(raw[:, :3] / 0.02).astype(np.int64)
    _, inv = np.unique(key, axis=0, return_inverse=True)
    ref = np.zeros((inv.max() + 1, 6))
    np.add.at(ref, inv.ravel(), raw)
    ref /= np.bincount(inv.ravel())[:, None]
    # row order: each reference voxel's nearest output point (a mean can sit on its voxel's
    # boundary within rounding, so sorting both by floor(mean / 0.02) can misalign them)
    assert len(pts) == len(ref)
    match = cKDTree(pts[:, :3]).query(ref[:, :3])[1]
    assert len(np.unique(match)) == len(ref)
    np.testing.assert_allclose(pts[match], ref, rtol=1e-5, atol=1e-4)


def test_unposed_auto_oracle(oracle):
    poses, depth, images = oracle
    med_h = float(np.median(poses[:, 2, 3]))
    pts, cams = P.unposed_points(images, DUSt3R.small(), alignment="auto", camera_height=med_h,
                                 size=48, niter=100, device="cpu", tsdf_device="cpu",
                                 return_cameras=True)
    assert pts.dtype == np.float32 and pts.shape[1] == 6 and len(pts) > 100
    assert abs(np.percentile(pts[:, 2], 1)) < 0.05  # floor at 0
    # output frame -> room: metric, z kept, a yaw of k * 90 degrees plus an xy shift
    s, R, t = (v.numpy() for v in align_poses(torch.tensor(cams), torch.tensor(poses)))
    assert abs(s - 1) < 0.02
    assert math.degrees(math.acos(min(1.0, R[2, 2]))) < 0.5 and abs(t[2]) < 0.03
    yaw = math.degrees(math.atan2(R[1, 0], R[0, 0]))
    assert abs((yaw + 45) % 90 - 45) < 0.5
    back = s * pts[:, :3].astype(np.float64) @ R.T + t
    assert np.median(_dist_to_room(back)) < 0.02


def test_unposed_gt_oracle(oracle):
    poses, depth, images = oracle
    for variant in ("pose_depth", "two_poses"):
        pts = P.unposed_points(images, DUSt3R.small(), alignment="gt", gt_cam2world=poses,
                               gt_depth0=depth[0], gt_variant=variant, size=48, niter=100,
                               device="cpu", tsdf_device="cpu")
        assert len(pts) > 100
        d = _dist_to_room(pts[:, :3].astype(np.float64))
        assert np.median(d) < 0.025, (variant, np.median(d))


def test_gt_alignment_exact():
    rng = np.random.default_rng(2)
    gt = _cameras(rng, k=4)
    M = _random_similarity(rng, scale=0.3)
    pred = M @ gt
    pred[:, :3, :3] /= 0.3
    depth_true = rng.uniform(1, 4, (4, 16, 16))
    from tun3d.recon.images import Preprocess
    scene = {"cam2world": pred, "depth": depth_true * 0.3, "frames": np.arange(4),
             "plans": [Preprocess((16, 16), (16, 16), (0, 0), (16, 16))] * 4}
    for variant in ("pose_depth", "two_poses"):
        s, poses = P.gt_alignment(scene, gt, depth_true[0], variant)
        assert abs(s - 1 / 0.3) < 1e-9
        np.testing.assert_allclose(poses, gt, atol=1e-9)
    with pytest.raises(ValueError, match="needs gt_depth0"):
        P.gt_alignment(scene, gt, None, "pose_depth")
    with pytest.raises(ValueError, match="variant"):
        P.gt_alignment(scene, gt, depth_true[0], "three")


def test_tiny_model_pipeline_plumbing():
    """The real network path (random weights): frame selection, pair inference, alignment, output."""
    torch.manual_seed(0)
    rng = np.random.default_rng(3)
    images = [rng.integers(0, 256, (48, 64, 3), dtype=np.uint8) for _ in range(5)]
    poses = _cameras(rng, k=5)
    scene = P.scene_from_images(images, DUSt3R.small(), cam2world=poses, num_frames=3, size=64,
                                niter=3, device="cpu", scene_graph="swin-1")
    np.testing.assert_array_equal(scene["frames"], [0, 2, 4])
    np.testing.assert_allclose(scene["cam2world"], poses[[0, 2, 4]], atol=1e-6)
    assert scene["pts3d"].shape == (3, 48, 64, 3) and scene["rgb"].shape == (3, 48, 64, 3)
    assert np.isfinite(scene["pts3d"]).all() and (scene["conf"] >= 0).all()
    # random weights give points kilometres apart: no voxel down-sampling here
    pts = P.posed_points(images, poses, DUSt3R.small(), conf_thr=0.0, num_frames=3, size=64,
                         niter=3, device="cpu", voxel_size=None)
    assert pts.shape[1] == 6 and np.isfinite(pts).all()
    with pytest.raises(ValueError, match="cam2world"):
        P.posed_points(images, poses[:2], DUSt3R.small(), size=64, niter=1, device="cpu")
    with pytest.raises(ValueError, match="alignment"):
        P.unposed_points(images, DUSt3R.small(), alignment="magic", size=64, niter=1,
                         device="cpu")
    with pytest.raises(FileNotFoundError, match="Hugging Face"):
        P.posed_points(images, poses, "/nonexistent/dust3r.pth")


def test_a_network_loaded_from_a_path_is_freed_before_the_alignment(monkeypatch):
    """Given a checkpoint path, the pipeline owns the network and drops it once the pairs are
    inferred (the GPU then holds only the alignment's tensors); the result is the same as with
    the model object passed in."""
    import weakref
    torch.manual_seed(0)
    rng = np.random.default_rng(4)
    images = [rng.integers(0, 256, (48, 64, 3), dtype=np.uint8) for _ in range(3)]
    poses = _cameras(rng, k=3)
    state = DUSt3R.small().state_dict()
    loaded = []

    def load(path, device):
        model = DUSt3R.small().eval()
        model.load_state_dict(state)
        loaded.append(weakref.ref(model))
        return model

    alive_at_alignment = []

    class Aligner(P.GlobalAligner):
        def __init__(self, *args, **kwargs):
            alive_at_alignment.append(loaded[0]() is not None)
            super().__init__(*args, **kwargs)

    monkeypatch.setattr(P, "load_dust3r", load)
    monkeypatch.setattr(P, "GlobalAligner", Aligner)
    kwargs = dict(cam2world=poses, size=64, niter=3, device="cpu")
    from_path = P.scene_from_images(images, "dust3r.pth", **kwargs)
    assert alive_at_alignment == [False]
    monkeypatch.undo()
    model = DUSt3R.small().eval()
    model.load_state_dict(state)
    from_object = P.scene_from_images(images, model, **kwargs)
    for key in ("pts3d", "conf", "cam2world"):
        np.testing.assert_allclose(from_path[key], from_object[key], rtol=1e-5, atol=1e-6)

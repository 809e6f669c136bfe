"""Global alignment: pose recovery from synthetic pairwise pointmaps (known depth + poses, per-pair
scale, noise, outliers), presets, geometry helpers and the visibility clean-up."""
import numpy as np
import pytest
import torch

from tun3d.recon.align import (GlobalAligner, align_poses, estimate_focal, procrustes,
                               quat_to_rotmat, rotmat_to_quat)
from tun3d.recon.images import make_pairs

H, W, F = 24, 32, 26.0
ROOM = (np.zeros(3), np.array([5.0, 4.0, 2.7]))
BOXES = [(np.array([3.6, 2.6, 0.0]), np.array([4.4, 3.6, 0.9])),
         (np.array([2.3, 3.2, 0.0]), np.array([2.9, 4.0, 1.8]))]


pytestmark = pytest.mark.usefixtures("one_thread")


def _look(eye, target):
    """OpenCV camera-to-world (x right, y down, z forward) looking from eye to target, z-up world."""
    z = target - eye
    z = z / np.linalg.norm(z)
    x = np.cross(z, [0, 0, 1.0])
    x = x / np.linalg.norm(x)
    y = np.cross(z, x)
    c2w = np.eye(4)
    c2w[:3, :3] = np.stack([x, y, z], 1)
    c2w[:3, 3] = eye
    return c2w


def _render(c2w, h=H, w=W, f=F):
    """Analytic depth (camera z) of the room interior plus boxes: [h,w]."""
    v, u = np.mgrid[0:h, 0:w].astype(np.float64)
    d_cam = np.stack([(u - w / 2) / f, (v - h / 2) / f, np.ones_like(u)], -1)
    d = d_cam @ c2w[:3, :3].T
    o = c2w[:3, 3]
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = 1.0 / d
        lo, hi = (ROOM[0] - o) * inv, (ROOM[1] - o) * inv
        t = np.maximum(lo, hi).min(-1)  # exit of the room box
        for blo, bhi in BOXES:
            a, b = (blo - o) * inv, (bhi - o) * inv
            tn, tf = np.minimum(a, b).max(-1), np.maximum(a, b).min(-1)
            hit = (tn <= tf) & (tn > 0)
            t = np.where(hit & (tn < t), tn, t)
    return t  # the ray direction has z_cam = 1, so t is the depth


def _scene(n=5, seed=0, h=H, w=W, f=F):
    rng = np.random.default_rng(seed)
    poses = []
    for k in range(n):
        eye = np.array([0.8 + 0.35 * k, 0.7 + 0.1 * rng.standard_normal(), 1.4 + 0.1 * k])
        target = np.array([2.5 + 0.4 * (k - n / 2), 3.6, 0.9 + 0.1 * rng.standard_normal()])
        poses.append(_look(eye, target))
    poses = np.stack(poses)
    depth = np.stack([_render(p, h, w, f) for p in poses])
    return poses, depth


def _world_points(c2w, depth, f=F):
    h, w = depth.shape
    v, u = np.mgrid[0:h, 0:w].astype(np.float64)
    cam = np.stack([(u - w / 2) / f * depth, (v - h / 2) / f * depth, depth], -1)
    return cam @ c2w[:3, :3].T + c2w[:3, 3]


def _predictions(poses, depth, noise=0.003, outliers=0.03, seed=1, f=F):
    """DUSt3R-like output: per directed pair (i, j), both views in camera i's frame, up to a
    random per-pair scale, with relative noise, gross outliers (low confidence)."""
    rng = np.random.default_rng(seed)
    pairs = make_pairs(len(poses), "complete")
    world = [_world_points(p, d, f) for p, d in zip(poses, depth)]
    h, w = depth.shape[1:]
    out = {k: [] for k in ("pts3d_1", "pts3d_2", "conf_1", "conf_2")}
    for i, j in pairs:
        s = rng.uniform(0.3, 3.0)
        w2c = np.linalg.inv(poses[i])
        for view, key in ((i, "1"), (j, "2")):
            p = world[view] @ w2c[:3, :3].T + w2c[:3, 3]
            p = p * (1 + noise * rng.standard_normal(p.shape))
            bad = rng.random((h, w)) < outliers
            p[bad] += rng.normal(0, 0.5, (bad.sum(), 3))
            conf = np.where(bad, 1.05, rng.uniform(4, 12, (h, w)))
            out["pts3d_" + key].append(s * p)
            out["conf_" + key].append(conf)
    res = {k: torch.tensor(np.stack(v), dtype=torch.float32) for k, v in out.items()}
    res["pairs"] = torch.tensor(pairs)
    return res


def _errors(est, true):
    """Max rotation (deg) and centre (m) errors after the best Sim(3) of est onto true."""
    s, R, T = align_poses(est.double(), true.double())
    Rs = R @ est.double()[:, :3, :3]
    cs = s * est.double()[:, :3, 3] @ R.T + T
    cosang = ((Rs.transpose(1, 2) @ true.double()[:, :3, :3]).diagonal(dim1=1, dim2=2).sum(-1) - 1) / 2
    rot = torch.rad2deg(torch.arccos(cosang.clamp(-1, 1))).max().item()
    return rot, (cs - true.double()[:, :3, 3]).norm(dim=-1).max().item()


@pytest.fixture(scope="module")
def synthetic():
    poses, depth = _scene()
    return torch.tensor(poses, dtype=torch.float32), depth, _predictions(poses, depth)


def test_recovers_poses_up_to_similarity(synthetic, device):
    poses, depth, pred = synthetic
    ga = GlobalAligner({k: v.to(device) for k, v in pred.items()})
    ga.init_mst()
    rot0, pos0 = _errors(ga.cam2world().detach().cpu(), poses)
    loss0 = ga().item()
    loss = ga.optimize(niter=300, lr=0.01, schedule="linear")
    ga = ga.cpu()
    rot, pos = _errors(ga.cam2world().detach(), poses)
    assert loss < loss0
    assert rot < 0.5 and pos < 0.01, (rot0, pos0, rot, pos)
    # focals and depth are recovered too (depth up to the same global scale)
    f = ga.focals().detach()
    assert ((f - F).abs() / F).max() < 0.01
    s = align_poses(ga.cam2world().detach().double(), poses.double())[0].item()
    rel = (s * ga.depthmaps().detach().double().numpy() - depth) / depth
    assert np.median(np.abs(rel)) < 0.005
    # scale gauge: geometric mean of the pair scales is base_scale
    R, _ = ga.pw_poses()
    scales = torch.linalg.det(R.detach()).abs() ** (1 / 3)
    assert abs(scales.log().mean().exp().item() - 0.5) < 1e-4


def test_cosine_schedule_and_presets_stay_fixed(synthetic):
    poses, _, pred = synthetic
    ga = GlobalAligner(pred)
    known = torch.tensor([True, False, True, False, False])
    ga.preset_poses(poses[known], mask=known)
    ga.preset_focals([F, F], mask=[1, 3])
    ga.preset_principal_points([[W / 2, H / 2]], mask=[4])
    ga.init_mst()
    ga.optimize(niter=300, schedule="cosine")
    c2w = ga.cam2world().detach()
    assert torch.equal(c2w[known], poses[known])
    assert torch.equal(ga.focals().detach()[[1, 3]], torch.tensor([F, F]))
    assert torch.equal(ga.principal_points().detach()[4], torch.tensor([W / 2, H / 2]))
    # two known poses fix the metric frame: no similarity needed for the others
    R_err = (c2w[:, :3, :3].transpose(1, 2) @ poses[:, :3, :3]).diagonal(dim1=1, dim2=2).sum(-1)
    ang = torch.rad2deg(torch.arccos(((R_err - 1) / 2).clamp(-1, 1)))
    assert ang.max() < 0.5
    assert (c2w[:, :3, 3] - poses[:, :3, 3]).norm(dim=-1).max() < 0.01


def test_all_poses_known_gives_metric_depth(synthetic):
    poses, depth, pred = synthetic
    ga = GlobalAligner(pred)
    ga.preset_poses(poses)
    ga.init_mst()
    ga.optimize(niter=100)
    assert torch.equal(ga.cam2world().detach(), poses)
    rel = (ga.depthmaps().detach().double().numpy() - depth) / depth
    assert np.median(np.abs(rel)) < 0.005


def test_one_known_pose(synthetic):
    poses, _, pred = synthetic
    ga = GlobalAligner(pred)
    ga.preset_poses(poses[2:3], mask=[2])
    ga.init_mst()
    ga.optimize(niter=300, pair_chunk=8)
    c2w = ga.cam2world().detach()
    assert torch.equal(c2w[2], poses[2])
    rot, pos = _errors(c2w, poses)  # the scale stays free with a single known pose
    assert rot < 0.5 and pos < 0.01, (rot, pos)


def test_chunked_backward_equals_full(synthetic):
    poses, _, pred = synthetic
    ga = GlobalAligner(pred)
    ga.preset_poses(poses[:1], mask=[0])  # one known pose: scale normalisation stays on
    ga.init_mst()
    with torch.no_grad():  # move off the init so every gradient is non-trivial
        for prm in ga.parameters():
            prm.add_(0.01 * torch.randn_like(prm))
    full = ga()
    full.backward()
    ref = {n: prm.grad.clone() for n, prm in ga.named_parameters() if prm.grad is not None}
    ga.zero_grad()
    loss = ga.backward_loss(pair_chunk=3)  # 20 pairs in 7 chunks
    torch.testing.assert_close(loss, full.detach())
    for n, prm in ga.named_parameters():
        if n in ref:
            torch.testing.assert_close(prm.grad, ref[n], rtol=1e-4, atol=1e-6)


def test_bad_inputs(synthetic):
    poses, _, pred = synthetic
    ga = GlobalAligner(pred)
    with pytest.raises(ValueError, match="rigid"):
        ga.preset_poses(poses * 2)
    with pytest.raises(ValueError, match="values for"):
        ga.preset_focals([1.0, 2.0])
    with pytest.raises(ValueError, match="> 0"):
        ga.preset_focals([-1.0] * 5)
    with pytest.raises(ValueError, match="schedule"):
        ga.optimize(niter=1, schedule="step")
    one_way = {k: v[:10] for k, v in pred.items()}  # only (i, j) with i < j
    ga = GlobalAligner(one_way)
    with pytest.raises(ValueError, match="symmetrize"):
        ga.init_mst()
    with pytest.raises(ValueError, match="in no pair"):
        GlobalAligner(pred, n_images=7)


def test_geometry_helpers():
    torch.manual_seed(0)
    q = torch.randn(50, 4, dtype=torch.float64)
    R = quat_to_rotmat(q)
    torch.testing.assert_close(R.transpose(1, 2) @ R, torch.eye(3, dtype=torch.float64).expand(50, 3, 3))
    assert torch.allclose(torch.linalg.det(R), torch.ones(50, dtype=torch.float64))
    torch.testing.assert_close(quat_to_rotmat(rotmat_to_quat(R)), R)
    # 180-degree rotations (w = 0) round-trip too
    flips = torch.diag_embed(torch.tensor([[1., -1, -1], [-1, 1, -1], [-1, -1, 1]], dtype=torch.float64))
    torch.testing.assert_close(quat_to_rotmat(rotmat_to_quat(flips)), flips)
    # weighted Procrustes recovers a similarity and ignores zero-weight outliers
    x = torch.randn(100, 3, dtype=torch.float64)
    s0, R0, T0 = 2.5, R[0], torch.tensor([1.0, -2.0, 0.5], dtype=torch.float64)
    y = s0 * x @ R0.T + T0
    y[:10] += 5.0
    w = torch.ones(100, dtype=torch.float64)
    w[:10] = 0
    s, Rf, Tf = procrustes(x, y, w)
    torch.testing.assert_close(s, torch.tensor(s0, dtype=torch.float64))
    torch.testing.assert_close(Rf, R0)
    torch.testing.assert_close(Tf, T0)
    # batched problems agree with one-by-one fits
    xb, yb, wb = torch.randn(4, 30, 3), torch.randn(4, 30, 3), torch.rand(4, 30)
    sb, Rb, Tb = procrustes(xb, yb, wb, batched=True)
    for k in range(4):
        sk, Rk, Tk = procrustes(xb[k], yb[k], wb[k])
        torch.testing.assert_close((sb[k], Rb[k], Tb[k]), (sk, Rk, Tk))
    # a reflection is never returned
    s, Rf, _ = procrustes(x, x * torch.tensor([1.0, 1.0, -1.0], dtype=torch.float64))
    assert torch.linalg.det(Rf) > 0
    # focal from an exact pointmap
    d = torch.rand(H, W, dtype=torch.float64) + 1
    v, u = torch.meshgrid(torch.arange(H, dtype=torch.float64), torch.arange(W, dtype=torch.float64),
                          indexing="ij")
    pts = torch.stack([(u - 15.0) / 30.0 * d, (v - 11.0) / 30.0 * d, d], -1)
    f = estimate_focal(pts, torch.tensor([15.0, 11.0], dtype=torch.float64))
    assert abs(f.item() - 30.0) < 1e-6


def _clean_reference(conf, pts, c2w, K, depth, tol, max_bad):
    """Pixel-by-pixel loop version of the visibility clean-up."""
    conf = conf.copy()
    n = len(conf)
    for i in range(n):
        for j in range(n):
            if i == j:
                continue
            w2c = np.linalg.inv(c2w[j])
            for y in range(H):
                for x in range(W):
                    p = w2c[:3, :3] @ pts[i, y, x] + w2c[:3, 3]
                    if p[2] <= 0:
                        continue
                    u = int(np.round(K[j, 0, 0] * p[0] / p[2] + K[j, 0, 2]))
                    v = int(np.round(K[j, 1, 1] * p[1] / p[2] + K[j, 1, 2]))
                    if 0 <= u < W and 0 <= v < H and p[2] < (1 - tol) * depth[j, v, u] \
                            and conf[i, y, x] < conf[j, v, u]:
                        conf[i, y, x] = min(conf[i, y, x], max_bad)
    return conf


def test_clean_pointcloud_matches_loop_reference(synthetic):
    poses, _, pred = synthetic
    pred = {k: v.clone() for k, v in pred.items()}
    # floaters: some pixels of pair (0, 1)'s view 0 pulled towards the camera, low confidence
    rng = np.random.default_rng(3)
    idx = rng.choice(H * W, 40, replace=False)
    p = pred["pts3d_1"][0].reshape(-1, 3)
    p[idx] *= 0.6
    c = pred["conf_1"][0].reshape(-1)
    c[idx] = 1.5
    mask = torch.ones(len(pred["pairs"]), dtype=torch.bool)
    mask[[k for k, (i, _) in enumerate(pred["pairs"].tolist()) if i == 0 and k != 0]] = False
    mask[[k for k, (_, j) in enumerate(pred["pairs"].tolist()) if j == 0]] = False
    pred = {k: v[mask] for k, v in pred.items()}
    ga = GlobalAligner(pred)
    ga.preset_poses(poses)
    ga.init_mst()
    ga.optimize(niter=30)
    got = ga.clean_pointcloud(tol=0.001, max_bad_conf=0.0)
    with torch.no_grad():
        ref = _clean_reference(ga.im_conf.numpy(), ga.pts3d().double().numpy(),
                               ga.cam2world().double().numpy(), ga.intrinsics().double().numpy(),
                               ga.depthmaps().double().numpy(), 0.001, 0.0)
    np.testing.assert_array_equal(got.numpy() == 0, ref == 0)
    np.testing.assert_allclose(got.numpy(), ref, rtol=0, atol=0)
    caught = (got[0].reshape(-1)[idx] == 0).sum().item()
    assert caught >= 20  # the floaters seen by another view (25 of 40 here) exercise the path
    assert torch.equal(ga.masks(got), got > 3.0) and torch.equal(ga.masks(), ga.im_conf > 3.0)

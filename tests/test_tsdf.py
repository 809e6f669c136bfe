"""kernels.TSDFVolume against analytic shapes and a dense numpy TSDF reference."""
import numpy as np
import pytest
import torch

from kernels import TSDFVolume

VOXEL, TRUNC = 0.025, 0.1


# ---- analytic RGB-D rendering (camera: x right, y down, z forward; depth along the optical axis)

def look_at(eye, target):
    """cam2world [4,4] of a camera at ``eye`` looking at ``target`` (world z up)."""
    eye = np.asarray(eye, float)
    z = np.asarray(target, float) - eye
    z /= np.linalg.norm(z)
    x = np.cross(z, [0.0, 0.0, 1.0])
    x /= np.linalg.norm(x)
    pose = np.eye(4)
    pose[:3, :3] = np.stack([x, np.cross(z, x), z], 1)
    pose[:3, 3] = eye
    return pose


def intrinsics(h, w, f):
    """Pinhole K; the principal point is off the image centre so no voxel row projects onto a pixel border."""
    return np.array([[f, 0.0, w / 2 - 0.37], [0.0, f, h / 2 + 0.21], [0.0, 0.0, 1.0]])


def pixel_rays(K, pose, h, w):
    """World ray origin [3] and directions [H,W,3] scaled so that the ray parameter is the depth."""
    col, row = np.meshgrid(np.arange(w), np.arange(h))
    cam = np.stack([(col - K[0, 2]) / K[0, 0], (row - K[1, 2]) / K[1, 1], np.ones((h, w))], -1)
    return pose[:3, 3], cam @ pose[:3, :3].T


def hit_sphere(o, d, centre, radius):
    oc = o - np.asarray(centre)
    a, b, c = (d * d).sum(-1), 2 * d @ oc, oc @ oc - radius ** 2
    disc = b * b - 4 * a * c
    t = (-b - np.sqrt(np.maximum(disc, 0))) / (2 * a)
    return np.where((disc > 0) & (t > 0), t, np.inf)


def hit_box(o, d, lo, hi):
    with np.errstate(divide="ignore", invalid="ignore"):
        t1, t2 = (np.asarray(lo) - o) / d, (np.asarray(hi) - o) / d
    near = np.minimum(t1, t2).max(-1)
    far = np.maximum(t1, t2).min(-1)
    return np.where((near <= far) & (near > 0), near, np.inf)


def hit_plane(o, d, height=0.0):
    with np.errstate(divide="ignore"):
        t = (height - o[2]) / d[..., 2]
    return np.where(t > 0, t, np.inf)


SPHERE = dict(centre=(0.3, -0.2, 1.0), radius=0.5)
BOX = dict(lo=(-0.4, -0.3, 0.2), hi=(0.4, 0.3, 0.7))


def surface_distance(shape, p):
    """Distance [N] of points [N,3] to the analytic surface of ``shape``."""
    if shape == "sphere":
        return np.abs(np.linalg.norm(p - SPHERE["centre"], axis=1) - SPHERE["radius"])
    if shape == "box":
        lo, hi = np.asarray(BOX["lo"]), np.asarray(BOX["hi"])
        c, half = (lo + hi) / 2, (hi - lo) / 2
        q = np.abs(p - c) - half
        return np.abs(np.linalg.norm(np.maximum(q, 0), axis=1) + np.minimum(q.max(1), 0))
    return np.abs(p[:, 2])


def ramp_color(p):
    """Colour of a world point: a linear ramp per channel (100 units per metre), uint8."""
    return np.clip(np.round(127.5 + 100.0 * p), 0, 255).astype(np.uint8)


def render(shape, pose, K, h, w):
    o, d = pixel_rays(K, pose, h, w)
    if shape == "sphere":
        t = hit_sphere(o, d, **SPHERE)
    elif shape == "box":
        t = hit_box(o, d, **BOX)
    elif shape == "plane":
        t = hit_plane(o, d)
    else:  # all three together
        t = np.minimum(np.minimum(hit_sphere(o, d, **SPHERE), hit_box(o, d, **BOX)), hit_plane(o, d))
    hit = np.isfinite(t)
    depth = np.where(hit, t, 0.0).astype(np.float32)
    color = ramp_color(o + d * np.where(hit, t, 0.0)[..., None])
    return depth, color


def orbit(target, n, radius, height):
    target = np.asarray(target, float)
    return [look_at(target + [radius * np.cos(a), radius * np.sin(a), height], target)
            for a in 2 * np.pi * (np.arange(n) + 0.25) / n]


def views(shape):
    if shape == "sphere":
        return orbit(SPHERE["centre"], 6, 2.0, 0.6)
    if shape == "box":
        return orbit((0.0, 0.0, 0.45), 6, 1.8, 1.0)
    return [look_at((0.0, -1.5, 1.5), (0.2, 0.5, 0.0)), look_at((1.2, 0.5, 1.4), (0.0, 0.8, 0.0)),
            look_at((-1.0, 1.0, 1.6), (0.3, 0.6, 0.0))]


H, W = 240, 320
K240 = intrinsics(H, W, 300.0)


def fuse(shape, device, voxel=VOXEL, trunc=TRUNC, **kwargs):
    vol = TSDFVolume(voxel, trunc, device, **kwargs)
    frames = []
    for pose in views(shape):
        depth, color = render(shape, pose, K240, H, W)
        frames.append((depth, color, pose))
        vol.integrate(torch.from_numpy(depth).to(device), torch.from_numpy(color).to(device),
                      torch.from_numpy(K240), torch.from_numpy(pose), depth_trunc=3.0)
    return vol, frames


# ---- dense numpy reference (same rules: nearest pixel, projective sdf, running average)

def reference_blocks(depth, K, pose, block_len, trunc, depth_trunc=3.0, eps=1e-4):
    """Blocks crossed by the band segments [d - trunc, d + trunc] of all valid pixels (exact, float64).

    Returns two arrays of ``block_keys``: ``sure`` (some segment runs more than ``eps``
    block lengths inside) and ``maybe`` (blocks a float32 walk may or may not visit: a segment
    only grazes them, or they are the other way round a block edge that a segment passes within eps).
    """
    rows, cols = np.nonzero((depth > 0) & (depth <= depth_trunc))
    d = depth[rows, cols].astype(np.float64)[:, None]
    ray = np.stack([(cols - K[0, 2]) / K[0, 0], (rows - K[1, 2]) / K[1, 1], np.ones(len(rows))], 1)
    ray = ray @ pose[:3, :3].T
    p0 = (pose[:3, 3] + ray * np.maximum(d - trunc, 1e-3)) / block_len
    p1 = (pose[:3, 3] + ray * (d + trunc)) / block_len
    seg = p1 - p0
    first = np.floor(np.minimum(p0, p1))
    n_planes = int((np.floor(np.maximum(p0, p1)) - first).max())
    planes = first[:, :, None] + 1 + np.arange(max(n_planes, 1))
    with np.errstate(divide="ignore", invalid="ignore"):
        t = ((planes - p0[:, :, None]) / seg[:, :, None]).reshape(len(d), -1)
    t = np.where((t > 0) & (t < 1), t, 2.0)  # 2: no crossing
    t = np.sort(np.concatenate([np.zeros((len(d), 1)), t, np.ones((len(d), 1))], 1), 1)
    inside = t[:, 1:] <= 1
    mids = np.where(inside, (t[:, :-1] + t[:, 1:]) / 2, 0)
    blocks = np.floor(p0[:, None] + mids[..., None] * seg[:, None]).astype(np.int64)
    short = inside & ((t[:, 1:] - t[:, :-1]) * np.linalg.norm(seg, axis=1, keepdims=True) < eps)
    sure = np.unique(block_keys(blocks[inside & ~short]))
    # a short interior piece: the walk may step the two axes in the other order
    r, k = np.nonzero(short[:, 1:-1] & inside[:, 2:])
    k = k + 1
    alt = blocks[r, k - 1] + blocks[r, k + 1] - blocks[r, k]
    maybe = np.setdiff1d(block_keys(np.concatenate([blocks[short], alt])), sure)
    return sure, maybe


def block_keys(b):
    """int64 keys of integer block coordinates [..., 3] (|b| < 2^20)."""
    b = np.asarray(b, np.int64) + (1 << 20)
    return (b[..., 0] << 42) | (b[..., 1] << 21) | b[..., 2]


def dense_reference(frames, K, lo, shape, voxel, trunc, block_size, depth_trunc=3.0):
    """tsdf, weight, rgb, band and 'ambiguous' masks on the voxel grid lo + [0, shape) (voxel units).

    Same rules as the kernel: a frame updates the voxels of the blocks its band segments cross
    (``reference_blocks``). A voxel is ambiguous when its outcome in some frame hinges on float
    rounding (its block is only grazed, it projects onto a pixel border, or its sdf is at -trunc).
    ``band`` marks voxels with |sdf| <= trunc in some frame, whatever their block.
    """
    idx = np.stack(np.meshgrid(*[np.arange(n) for n in shape], indexing="ij"), -1).reshape(-1, 3)
    pts = (idx + lo) * voxel
    block_of = block_keys(np.floor_divide(idx + lo, block_size))
    n = len(pts)
    tsdf, weight, rgb = np.zeros(n), np.zeros(n), np.zeros((n, 3))
    band = np.zeros(n, bool)
    ambiguous = np.zeros(n, bool)
    all_sure, all_maybe = [], []
    for depth, color, pose in frames:
        sure, maybe = reference_blocks(depth, K, pose, voxel * block_size, trunc, depth_trunc)
        all_sure.append(sure)
        all_maybe.append(maybe)
        touched = np.isin(block_of, sure)
        h, w = depth.shape
        pc = (pts - pose[:3, 3]) @ pose[:3, :3]
        z = pc[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            u = K[0, 0] * pc[:, 0] / z + K[0, 2]
            v = K[1, 1] * pc[:, 1] / z + K[1, 2]
        ok = (z > 0) & (u >= -0.5) & (v >= -0.5) & (u < w - 0.5) & (v < h - 0.5)
        col = np.floor(np.where(ok, u, 0) + 0.5).astype(int)
        row = np.floor(np.where(ok, v, 0) + 0.5).astype(int)
        d = depth[row, col].astype(np.float64)
        sdf = d - z
        ok &= (d > 0) & (d <= depth_trunc) & (sdf >= -trunc)
        band |= ok & (np.abs(sdf) <= trunc)
        near_border = ((np.abs((u + 0.5) % 1.0 - 0.5) > 0.5 - 1e-4)
                       | (np.abs((v + 0.5) % 1.0 - 0.5) > 0.5 - 1e-4))
        ambiguous |= (z > 0) & (near_border | (np.abs(sdf + trunc) < 1e-5))
        ambiguous |= np.isin(block_of, maybe)
        ok &= touched
        f = np.minimum(1.0, sdf / trunc)
        nw = weight + 1
        tsdf = np.where(ok, (tsdf * weight + f) / nw, tsdf)
        rgb = np.where(ok[:, None], (rgb * weight[:, None] + color[row, col]) / nw[:, None], rgb)
        weight = np.where(ok, nw, weight)
    return dict(coords=idx + lo, tsdf=tsdf, weight=weight, rgb=rgb, band=band, ambiguous=ambiguous,
                sure_blocks=np.unique(np.concatenate(all_sure)),
                maybe_blocks=np.setdiff1d(np.concatenate(all_maybe), np.concatenate(all_sure)))


def reference_points(coords, tsdf, weight, rgb, voxel, weight_threshold=1.0):
    """Zero crossings on the dense grid (same rule as extract_points), as dicts keyed by edge."""
    table = {tuple(c): i for i, c in enumerate(coords.tolist())}
    out = {}
    for i, c in enumerate(coords.tolist()):
        for axis in range(3):
            n = list(c)
            n[axis] += 1
            j = table.get(tuple(n))
            if j is None:
                continue
            f0, f1 = tsdf[i], tsdf[j]
            if min(weight[i], weight[j]) >= weight_threshold and abs(f0) < 1 and abs(f1) < 1 \
                    and (f0 < 0) != (f1 < 0):
                mu = f0 / (f0 - f1)
                p = np.array(c, float)
                p[axis] += mu
                out[(tuple(c), axis)] = (p * voxel, rgb[i] + mu * (rgb[j] - rgb[i]))
    return out


# ---- tests

def distance_to_box_edges(p):
    """Distance [N] of points [N,3] on or near the box to its nearest edge (second-nearest face plane)."""
    faces = np.abs(np.concatenate([p - BOX["lo"], p - BOX["hi"]], 1))
    return np.sort(faces, 1)[:, 1]


@pytest.mark.parametrize("shape", ["sphere", "box", "plane"])
def test_surface_within_half_voxel(shape, device):
    vol, _ = fuse(shape, device)
    xyz, rgb = vol.extract_points()
    assert xyz.device.type == device.type and xyz.dtype == torch.float32 and rgb.dtype == torch.uint8
    p = xyz.cpu().double().numpy()
    assert len(p) > 1000
    err = surface_distance(shape, p)
    assert err.max() < TRUNC  # every point is inside the truncation band of the true surface
    # Projective sdf (Open3D's rule: depth - z) is biased where a view sees the surface at a
    # grazing angle: inside a silhouette the ray's chord through the shape is longer than the
    # distance to the surface. Near convex edges seen from several sides it is worse: a voxel just
    # outside one face lies "behind" the adjacent face in another view and gets a negative value,
    # which rounds the edge by up to sdf_trunc. So: 95% of the points (away from box edges) within
    # half a voxel; all of them within half a voxel on the plane (no silhouettes), one elsewhere.
    away = distance_to_box_edges(p) > TRUNC if shape == "box" else np.ones(len(p), bool)
    assert away.mean() > 0.3
    assert np.percentile(err[away], 95) < VOXEL / 2, np.percentile(err[away], 95)
    assert err[away].max() < (VOXEL / 2 if shape == "plane" else VOXEL), err[away].max()
    # colour carried through: the ramp evaluated at the point, up to the position error
    diff = np.abs(rgb.cpu().numpy().astype(float) - ramp_color(p).astype(float))[away]
    assert np.percentile(diff, 95) <= 100.0 * VOXEL / 2 + 1, np.percentile(diff, 95)
    assert diff.max() <= 100.0 * 2 * VOXEL + 1, diff.max()


def test_combined_scene(device):
    vol, _ = fuse("all", device)
    p = vol.extract_points()[0].cpu().double().numpy()
    err = np.min([surface_distance(s, p) for s in ("sphere", "box", "plane")], axis=0)
    assert len(p) > 1000 and err.max() < TRUNC
    assert np.percentile(err, 95) < VOXEL / 2, np.percentile(err, 95)


@pytest.mark.parametrize("block_size", [8, 4])
def test_matches_dense_reference(block_size, device):
    """Blocks, voxel values and points equal a dense numpy TSDF with an exact block walk."""
    vol, frames = fuse("sphere", device, block_size=block_size)
    blocks = block_keys(vol.block_coords().cpu().numpy())
    coords, tsdf, weight, rgb = (t.cpu().numpy() for t in vol.voxels())
    lo = coords.min(0) - 2
    shape = coords.max(0) + 3 - lo
    ref = dense_reference(frames, K240, lo, shape, VOXEL, TRUNC, block_size)
    assert np.isin(ref["sure_blocks"], blocks).all()
    assert np.isin(blocks, np.concatenate([ref["sure_blocks"], ref["maybe_blocks"]])).all()
    assert len(ref["maybe_blocks"]) <= 0.02 * len(blocks)

    flat = np.ravel_multi_index((coords - lo).T, shape)
    ok = ~ref["ambiguous"][flat]
    assert ok.mean() > 0.98
    observed = np.zeros(np.prod(shape), bool)
    observed[flat] = True
    assert not np.any((ref["weight"] > 0) & ~observed & ~ref["ambiguous"])
    np.testing.assert_allclose(tsdf[ok], ref["tsdf"][flat][ok], atol=2e-5)
    np.testing.assert_array_equal(weight[ok], ref["weight"][flat][ok])
    np.testing.assert_allclose(rgb[ok], ref["rgb"][flat][ok], atol=1e-3)
    # the block walk covers the truncation band: nearly every band voxel was updated
    missed = ref["band"] & ~observed
    assert missed.sum() <= 1e-3 * ref["band"].sum(), (missed.sum(), ref["band"].sum())

    # extraction: the dense zero-crossing rule on the reference grid, on unambiguous edges
    xyz, prgb = (t.cpu().numpy() for t in vol.extract_points())
    seen = ref["weight"] > 0
    edges = reference_points(ref["coords"][seen], ref["tsdf"][seen], ref["weight"][seen],
                             ref["rgb"][seen], VOXEL)

    def clean(c, axis):
        n = np.array(c)
        n[axis] += 1
        return not ref["ambiguous"][np.ravel_multi_index(np.array([c, n]).T - lo[:, None], shape)].any()

    kept = [v for k, v in edges.items() if clean(*k)]
    assert len(kept) > 0.95 * len(edges)
    dist, nearest = _nearest(xyz.astype(np.float64), np.array([p for p, _ in kept]))
    assert dist.max() < 1e-5, dist.max()
    np.testing.assert_allclose(prgb[nearest].astype(float), np.array([c for _, c in kept]), atol=0.5 + 1e-3)
    # every other kernel point lies on an edge with an ambiguous end
    extra = np.ones(len(xyz), bool)
    extra[nearest] = False
    q = xyz[extra].astype(np.float64) / VOXEL
    axis = np.abs(q - np.round(q)).argmax(1)
    start = np.round(q).astype(np.int64)
    start[np.arange(len(q)), axis] = np.floor(q[np.arange(len(q)), axis]).astype(np.int64)
    assert all(not clean(list(c), a) for c, a in zip(start.tolist(), axis.tolist()))


@pytest.mark.parametrize("threshold", [1.0, 3.0])
def test_extraction_rule_on_the_volume_voxels(threshold, device):
    """extract_points equals the zero-crossing rule applied in numpy to the volume's own voxels."""
    vol, _ = fuse("box", device, block_size=4)
    coords, tsdf, weight, rgb = (t.cpu().numpy().astype(np.float64) for t in vol.voxels())
    ref = reference_points(coords.astype(np.int64), tsdf, weight, rgb, VOXEL, threshold)
    xyz, prgb = (t.cpu().numpy() for t in vol.extract_points(weight_threshold=threshold))
    assert len(xyz) == len(ref) > 100
    dist, nearest = _nearest(xyz.astype(np.float64), np.array([p for p, _ in ref.values()]))
    assert dist.max() < 1e-5
    assert len(set(nearest.tolist())) == len(ref)
    np.testing.assert_allclose(prgb[nearest], np.array([c for _, c in ref.values()]), atol=0.5 + 1e-3)


def _nearest(points, queries):
    from scipy.spatial import cKDTree
    return cKDTree(points).query(queries)


def test_memory_follows_surface(device):
    """Blocks sit only near the surface; their number grows with its area, not the enclosed volume."""
    voxel, trunc = 0.01, 0.04
    block_len = 8 * voxel
    centre = np.array(SPHERE["centre"])
    counts = []
    for radius in (0.5, 1.0):
        vol = TSDFVolume(voxel, trunc, device)
        for pose in orbit(centre, 6, radius + 1.5, 0.6):
            o, d = pixel_rays(K240, pose, H, W)
            t = hit_sphere(o, d, centre, radius)
            depth = torch.from_numpy(np.where(np.isfinite(t), t, 0).astype(np.float32)).to(device)
            vol.integrate(depth, torch.zeros(H, W, 3, dtype=torch.uint8, device=device), K240, pose)
        blocks = vol.block_coords().cpu().numpy()
        assert vol.num_blocks == len(blocks) > 0
        assert vol.pool_blocks <= max(2 * vol.num_blocks, 1024)  # grown by doubling from 1024
        # each block was crossed by a band segment: its centre is within band + half-diagonal
        reach = trunc * np.sqrt(1 + (W / 2 / 300.0) ** 2 + (H / 2 / 300.0) ** 2) + block_len * np.sqrt(3) / 2
        centres = (blocks + 0.5) * block_len
        assert np.abs(np.linalg.norm(centres - centre, axis=1) - radius).max() <= reach
        counts.append(len(blocks))
    bbox_blocks = np.prod(blocks.max(0) - blocks.min(0) + 1)
    assert counts[1] < 0.25 * bbox_blocks, (counts[1], bbox_blocks)
    assert 2.5 < counts[1] / counts[0] < 5, counts  # area grows x4, volume x8


def test_cpu_and_device_agree(device):
    """Bitwise equal on CPU; on CUDA equal up to float-rounding ties (FMA contraction may flip a
    nearest-pixel or block-boundary decision with probability ~1e-6 each)."""
    vol_d, _ = fuse("all", device)
    vol_c, _ = fuse("all", "cpu")
    xd, cd = (t.cpu() for t in vol_d.extract_points())
    xc, cc = vol_c.extract_points()
    if device.type == "cpu":
        assert torch.equal(vol_d.block_coords(), vol_c.block_coords())
        assert torch.equal(xd, xc) and torch.equal(cd, cc)
        return
    bd = {tuple(b) for b in vol_d.block_coords().cpu().tolist()}
    bc = {tuple(b) for b in vol_c.block_coords().tolist()}
    assert len(bd ^ bc) <= 0.002 * len(bc)
    assert abs(len(xd) - len(xc)) <= 0.002 * len(xc)
    dist, nearest = _nearest(xc.double().numpy(), xd.double().numpy())
    matched = dist < 1e-4
    assert matched.mean() >= 0.998
    assert (cd[matched].int() - cc[nearest[matched]].int()).abs().max() <= 1


def test_growth_from_a_tiny_table(monkeypatch, device):
    """Starting from a 4-block pool (16-slot table), the first frame overflows the table and the
    pool several times; the grown volume equals one that never had to grow."""
    import kernels.tsdf as tsdf_module
    roomy, _ = fuse("plane", device)
    monkeypatch.setattr(tsdf_module, "_INITIAL_BLOCKS", 4)
    grown, _ = fuse("plane", device)
    assert grown.num_blocks == roomy.num_blocks > 64
    assert torch.equal(grown.block_coords(), roomy.block_coords())
    for a, b in zip(grown.voxels(), roomy.voxels()):
        assert torch.equal(a, b)
    for a, b in zip(grown.extract_points(), roomy.extract_points()):
        assert torch.equal(a, b)


def test_allocation_tile_does_not_change_the_result(monkeypatch, device):
    """One pixel a thread (CUDA's setting) and 4x4 tiles with a block cache (CPU's) agree exactly."""
    import kernels.tsdf as tsdf_module
    results = []
    for tile in (1, 3, 4):
        monkeypatch.setitem(tsdf_module._ALLOC_TILE, device.type, tile)
        vol, _ = fuse("all", device)
        results.append((vol.block_coords(), *vol.voxels()))
    for other in results[1:]:
        for a, b in zip(results[0], other):
            assert torch.equal(a, b)


def test_block_cap_drops_with_warning():
    full, _ = fuse("sphere", "cpu")
    with pytest.warns(RuntimeWarning, match="dropped"):
        capped, _ = fuse("sphere", "cpu", max_blocks=20)
    assert capped.num_blocks == capped.pool_blocks == 20
    xyz_c = capped.extract_points()[0].double().numpy()
    xyz_f = full.extract_points()[0].double().numpy()
    assert 0 < len(xyz_c) < len(xyz_f)
    assert _nearest(xyz_f, xyz_c)[0].max() < 1e-5  # the stored blocks' points are the full volume's


def test_empty_and_invalid_depth(device):
    vol = TSDFVolume(VOXEL, TRUNC, device)
    depth = torch.zeros(8, 10, device=device)
    depth[0, 0], depth[1, 1], depth[2, 2] = float("nan"), float("inf"), 5.0  # all invalid
    vol.integrate(depth, torch.zeros(8, 10, 3, dtype=torch.uint8, device=device),
                  intrinsics(8, 10, 10.0), np.eye(4))
    assert vol.num_blocks == 0
    xyz, rgb = vol.extract_points()
    assert xyz.shape == (0, 3) and rgb.shape == (0, 3)
    assert [t.shape[0] for t in vol.voxels()] == [0, 0, 0, 0]


def test_far_from_origin_and_negative_coords(device):
    """A sphere 100 km away fuses as well (block keys are signed), relative to its centre."""
    offset = np.array([-1.0e5, 2.0e4, -3.0e3])
    vol = TSDFVolume(VOXEL, TRUNC, device)
    for pose in views("sphere"):
        depth, color = render("sphere", pose, K240, H, W)
        shifted = pose.copy()
        shifted[:3, 3] += offset
        vol.integrate(torch.from_numpy(depth).to(device), torch.from_numpy(color).to(device), K240, shifted)
    p = vol.extract_points()[0].cpu().double().numpy() - offset
    err = surface_distance("sphere", p)
    # float32 world coordinates at 1e5 m carry ~8 mm of rounding, on top of the fusion error
    assert len(p) > 1000 and np.percentile(err, 95) < VOXEL / 2 + 0.008


def test_bad_inputs(device):
    vol = TSDFVolume(VOXEL, TRUNC, device)
    depth = torch.ones(6, 8, device=device)
    color = torch.zeros(6, 8, 3, dtype=torch.uint8, device=device)
    K, pose = intrinsics(6, 8, 10.0), np.eye(4)
    with pytest.raises(ValueError, match="depth"):
        vol.integrate(depth[None], color, K, pose)
    with pytest.raises(TypeError, match="depth"):
        vol.integrate((depth * 1000).to(torch.int32), color, K, pose)
    with pytest.raises(TypeError, match="color"):
        vol.integrate(depth, color.float(), K, pose)
    with pytest.raises(ValueError, match="color"):
        vol.integrate(depth, color[:5], K, pose)
    with pytest.raises(ValueError, match="K"):
        vol.integrate(depth, color, np.eye(4), pose)
    with pytest.raises(ValueError, match="K"):
        vol.integrate(depth, color, np.full((3, 3), np.nan), pose)
    with pytest.raises(ValueError, match="K"):
        vol.integrate(depth, color, -K, pose)
    with pytest.raises(ValueError, match="cam2world"):
        vol.integrate(depth, color, K, np.full((4, 4), np.nan))
    with pytest.raises(ValueError, match="cam2world"):
        vol.integrate(depth, color, K, np.eye(4)[:3])
    with pytest.raises(ValueError, match="cam2world"):
        vol.integrate(depth, color, K, np.diag([2.0, 2.0, 2.0, 1.0]))
    with pytest.raises(ValueError, match="cam2world"):
        vol.integrate(depth, color, K, np.diag([1.0, 1.0, -1.0, 1.0]))
    with pytest.raises(TypeError, match="cam2world"):
        vol.integrate(depth, color, K, [[1, 0, 0, 0]] * 4)
    with pytest.raises(ValueError, match="depth_trunc"):
        vol.integrate(depth, color, K, pose, depth_trunc=-1.0)
    far = np.eye(4)
    far[0, 3] = 1e9
    with pytest.raises(ValueError, match="range"):
        vol.integrate(depth, color, K, far)
    other = "cpu" if device.type == "cuda" else None
    if other is not None:
        with pytest.raises(ValueError, match="device"):
            vol.integrate(depth.to(other), color, K, pose)
    with pytest.raises(ValueError, match="voxel_size"):
        TSDFVolume(0.0, TRUNC, device)
    with pytest.raises(ValueError, match="sdf_trunc"):
        TSDFVolume(VOXEL, float("nan"), device)
    with pytest.raises(ValueError, match="block_size"):
        TSDFVolume(VOXEL, TRUNC, device, block_size=0)
    with pytest.raises(ValueError, match="max_blocks"):
        TSDFVolume(VOXEL, TRUNC, device, max_blocks=0)
    with pytest.raises(ValueError, match="weight_threshold"):
        vol.extract_points(weight_threshold=float("nan"))
    assert vol.num_blocks == 0  # nothing was integrated by the failed calls


@pytest.mark.parametrize("per_batch, initial_blocks", [(32, 1024), (4, 4)])
def test_frames_at_once_equal_one_by_one(monkeypatch, device, per_batch, initial_blocks):
    """integrate_frames gives the volume of integrate called frame by frame, also when the frames
    span several batches and the table and pool grow inside a batch."""
    import kernels.tsdf as tsdf_module
    poses = orbit((0.0, 0.0, 0.45), 9, 1.8, 1.0)
    frames = [render("box", pose, K240, H, W) for pose in poses]
    depths = torch.from_numpy(np.stack([d for d, _ in frames])).to(device)
    colors = torch.from_numpy(np.stack([c for _, c in frames])).to(device)
    one = TSDFVolume(VOXEL, TRUNC, device)
    for depth, color, pose in zip(depths, colors, poses):
        one.integrate(depth, color, K240, pose)
    monkeypatch.setattr(tsdf_module, "FRAMES_PER_BATCH", per_batch)
    monkeypatch.setattr(tsdf_module, "_INITIAL_BLOCKS", initial_blocks)
    many = TSDFVolume(VOXEL, TRUNC, device)
    many.integrate_frames(depths, colors, np.stack([K240] * len(poses)), np.stack(poses))
    assert many.num_blocks == one.num_blocks > 64
    assert torch.equal(many.block_coords(), one.block_coords())
    for a, b in zip(many.voxels(), one.voxels()):
        assert torch.equal(a, b)
    with pytest.raises(ValueError, match="cam2world"):
        many.integrate_frames(depths, colors, K240, np.stack(poses[:3]))
    with pytest.raises(ValueError, match="colors"):
        many.integrate_frames(depths, colors[:3], K240, np.stack(poses))

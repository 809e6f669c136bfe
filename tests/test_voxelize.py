"""kernels.voxelize against a slow numpy reference (dict of cells in first-occurrence order)."""
import numpy as np
import pytest
import torch

import kernels


def reference_voxelize(points, voxel_size, features, batch):
    """Plain-Python reference: cells in order of first point, mean / first feature per cell."""
    cells = np.floor(points.astype(np.float64) / voxel_size).astype(np.int64)
    index = {}
    inverse = np.empty(len(points), dtype=np.int64)
    for i, cell in enumerate(map(tuple, np.concatenate([batch[:, None], cells], 1))):
        inverse[i] = index.setdefault(cell, len(index))
    coords = np.array(list(index), dtype=np.int64).reshape(-1, 4)
    mean = np.zeros((len(index), features.shape[1]), dtype=np.float64)
    np.add.at(mean, inverse, features.astype(np.float64))
    mean /= np.bincount(inverse, minlength=len(index))[:, None]
    first = np.zeros((len(index), features.shape[1]), dtype=features.dtype)
    for i in range(len(points) - 1, -1, -1):
        first[inverse[i]] = features[i]
    return coords, mean, first, inverse


def _cloud(kind, n, rng):
    if kind == "random":
        return rng.uniform(-3, 3, (n, 3)).astype(np.float32)
    if kind == "one_voxel":
        return rng.uniform(0.2, 0.3, (n, 3)).astype(np.float32)
    if kind == "duplicates":
        base = rng.uniform(0, 1, (max(n // 10, 1), 3)).astype(np.float32)
        return base[rng.integers(0, len(base), n)]
    if kind == "far":
        return (rng.uniform(-1, 1, (n, 3)) + np.array([1e4, -2e4, 3e3])).astype(np.float32)
    if kind == "negative":
        return rng.uniform(-5, -0.001, (n, 3)).astype(np.float32)
    raise ValueError(kind)


@pytest.mark.parametrize("kind", ["random", "one_voxel", "duplicates", "far", "negative"])
@pytest.mark.parametrize("n", [1, 257, 5000])
def test_matches_reference(device, kind, n):
    rng = np.random.default_rng(n)
    pts = _cloud(kind, n, rng)
    feats = rng.normal(size=(n, 5)).astype(np.float32)
    batch = rng.integers(0, 3, n)
    voxel = 0.1 if kind != "far" else 0.05
    ref_coords, ref_mean, ref_first, ref_inv = reference_voxelize(pts, voxel, feats, batch)

    t = lambda a: torch.from_numpy(a).to(device)
    coords, mean, inverse = kernels.voxelize(t(pts), voxel, t(feats), t(batch), reduce="mean")
    assert coords.dtype == torch.int32 and inverse.dtype == torch.int64
    np.testing.assert_array_equal(coords.cpu().numpy(), ref_coords)
    np.testing.assert_array_equal(inverse.cpu().numpy(), ref_inv)
    np.testing.assert_allclose(mean.cpu().numpy(), ref_mean, rtol=1e-5, atol=1e-5)

    coords_f, first, inverse_f = kernels.voxelize(t(pts), voxel, t(feats), t(batch), reduce="first")
    np.testing.assert_array_equal(coords_f.cpu().numpy(), ref_coords)
    np.testing.assert_array_equal(inverse_f.cpu().numpy(), ref_inv)
    np.testing.assert_array_equal(first.cpu().numpy(), ref_first)


def test_random_reduction_picks_a_member_point(device):
    rng = np.random.default_rng(3)
    pts = torch.from_numpy(_cloud("duplicates", 3000, rng)).to(device)
    feats = torch.arange(3000, dtype=torch.float32, device=device)[:, None]
    gen = torch.Generator().manual_seed(1)
    coords, chosen, inverse = kernels.voxelize(pts, 0.05, feats, reduce="random", generator=gen)
    chosen = chosen[:, 0].long()
    # the chosen point belongs to its voxel
    assert torch.equal(inverse[chosen], torch.arange(len(coords), device=device))
    # reproducible with the same seed, and not always the first point
    again = kernels.voxelize(pts, 0.05, feats, reduce="random",
                             generator=torch.Generator().manual_seed(1))[1][:, 0].long()
    assert torch.equal(chosen, again)
    first = kernels.voxelize(pts, 0.05, feats, reduce="first")[1][:, 0].long()
    assert not torch.equal(chosen, first)
    # without a generator: drawn on the points' device, seeded by torch.manual_seed
    drawn = []
    for _ in range(2):
        torch.manual_seed(5)
        drawn.append(kernels.voxelize(pts, 0.05, feats, reduce="random")[1][:, 0].long())
    assert torch.equal(drawn[0], drawn[1]) and not torch.equal(drawn[0], first)
    assert torch.equal(inverse[drawn[0]], torch.arange(len(coords), device=device))


def test_mean_is_deterministic_and_large(device):
    rng = np.random.default_rng(7)
    pts = torch.from_numpy(rng.uniform(0, 4, (100_000, 3)).astype(np.float32)).to(device)
    feats = torch.from_numpy(rng.normal(size=(100_000, 3)).astype(np.float32)).to(device)
    a = kernels.voxelize(pts, 0.2, feats)
    b = kernels.voxelize(pts, 0.2, feats)
    for x, y in zip(a, b):
        assert torch.equal(x, y)
    ref = torch.zeros(len(a[0]), 3, dtype=torch.float64, device=device).index_add_(
        0, a[2], feats.double()) / torch.bincount(a[2])[:, None]
    torch.testing.assert_close(a[1].double(), ref, rtol=1e-5, atol=1e-5)


def test_without_features_reduces_points(device):
    pts = torch.tensor([[0.01, 0.02, 0.03], [0.05, 0.04, 0.03], [1.0, 1.0, 1.0]], device=device)
    coords, feats, inverse = kernels.voxelize(pts, 0.1)
    assert coords.tolist() == [[0, 0, 0, 0], [0, 10, 10, 10]]
    torch.testing.assert_close(feats[0], pts[:2].mean(0))
    assert inverse.tolist() == [0, 0, 1]


def test_gradcheck_mean():
    rng = np.random.default_rng(0)
    pts = torch.from_numpy(_cloud("duplicates", 40, rng))
    feats = torch.randn(40, 3, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda f: kernels.voxelize(pts, 0.1, f)[1], (feats,))


def test_empty_input(device):
    coords, feats, inverse = kernels.voxelize(torch.empty(0, 3, device=device), 0.1,
                                              torch.empty(0, 4, device=device))
    assert coords.shape == (0, 4) and feats.shape == (0, 4) and inverse.shape == (0,)


@pytest.mark.parametrize("kwargs, error, match", [
    (dict(points=torch.tensor([[0.0, float("nan"), 0.0]])), ValueError, "points"),
    (dict(points=torch.tensor([[0.0, float("inf"), 0.0]])), ValueError, "points"),
    (dict(points=torch.zeros(4, 2)), ValueError, "points"),
    (dict(points=torch.zeros(4, 3, dtype=torch.int32)), TypeError, "points"),
    (dict(points=np.zeros((4, 3))), TypeError, "points"),
    (dict(voxel_size=-0.1), ValueError, "voxel_size"),
    (dict(voxel_size=0.0), ValueError, "voxel_size"),
    (dict(features=torch.zeros(3, 2)), ValueError, "features"),
    (dict(batch=torch.zeros(4)), TypeError, "batch"),
    (dict(batch=-torch.ones(4, dtype=torch.int64)), ValueError, "batch"),
    (dict(reduce="max"), ValueError, "reduce"),
    (dict(points=torch.tensor([[0.0, 0, 0], [1e9, 0, 0], [0, 1e9, 0], [0, 0, 1e9]])), ValueError, "voxel"),
])
def test_bad_input(kwargs, error, match):
    args = dict(points=torch.zeros(4, 3), voxel_size=0.1)
    args.update(kwargs)
    with pytest.raises(error, match=match):
        kernels.voxelize(**args)


@pytest.mark.gpu
@pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device")
def test_mismatched_devices():
    with pytest.raises(ValueError, match="device"):
        kernels.voxelize(torch.zeros(4, 3), 0.1, torch.zeros(4, 2, device="cuda"))

"""The tile layout (kernels.sparse.tile_conv: implicit-GEMM Warp kernels for a conv and its
gradients) against the pair layout: forward, input and weight gradients of every conv kind, low precision,
and when the layout is (not) chosen."""
import pytest
import torch

import kernels.sparse as sp
import kernels.sparse.functional as spf
from kernels.sparse import tile_conv


def _voxels(device, channels, seed=0):
    """~1000 voxels of 2 batch items on a 12^3 grid at tensor stride 2: 16 whole tile blocks
    and a partial one (two weight-gradient chunks)."""
    gen = torch.Generator().manual_seed(seed)
    coords = (torch.rand(2, 12, 12, 12, generator=gen) < 0.3).nonzero().int()
    coords[:, 1:] *= 2
    feats = torch.randn(len(coords), channels, generator=gen)
    return sp.SparseTensor(feats.to(device), coords.to(device), 2)


def _conv_of(kind, x):
    """(input, kernel size, fn(input, weight) -> SparseTensor) of one conv kind on x's voxels."""
    if kind == "submanifold":
        return x, 3, lambda a, w: sp.conv(a, w, 3)
    if kind == "strided2":
        return x, 2, lambda a, w: sp.conv(a, w, 2, stride=2)
    if kind == "strided3":
        return x, 3, lambda a, w: sp.conv(a, w, 3, stride=2)
    if kind == "transposed":  # from x's stride-4 downsampling back onto x's voxels
        coarse = sp.max_pool(x, 2, 2)
        return coarse, 3, lambda a, w: sp.conv_transpose(a, w, 3, 2, target=x)
    return x, 2, lambda a, w: sp.conv_transpose(a, w, 2, 2, generative=True)


def _run(x, weight, fn, tile, monkeypatch):
    """Output and the gradients of a fixed linear loss, with the tile layout on or off."""
    monkeypatch.setitem(spf.TILE_MIN_FILL, x.device.type, 0.0 if tile else None)
    feats = x.feats.clone().requires_grad_(True)
    w = weight.clone().requires_grad_(True)
    out = fn(x.replace(feats), w).feats
    probe = torch.linspace(-1, 1, out.numel(), device=out.device).view_as(out)
    (out * probe).sum().backward()
    return out.detach(), feats.grad, w.grad


def _assert_tile_matches_pairs(x, weight, fn, monkeypatch):
    """Output, input and weight gradients of the tile layout equal the pair layout's (fp32 sums of
    the same products in another order)."""
    monkeypatch.setattr(spf, "PADDED_MAX_ELEMENTS", {"cpu": (0, 0), "cuda": (0, 0)})
    monkeypatch.setattr(spf, "GATHER_MIN_FILL", {"cpu": (None,) * 3, "cuda": (None,) * 3})
    tile = _run(x, weight, fn, True, monkeypatch)
    pairs = _run(x, weight, fn, False, monkeypatch)
    assert tile[0].shape == pairs[0].shape and tile[0].shape[0] > tile_conv.TILE_ROWS
    for got, want in zip(tile, pairs):
        torch.testing.assert_close(got, want, rtol=1e-5, atol=1e-5 * want.abs().max().item())


@pytest.mark.parametrize("kind", ["submanifold", "strided2", "strided3", "transposed", "generative"])
def test_tile_layout_matches_pairs(device, kind, monkeypatch):
    x, k, fn = _conv_of(kind, _voxels(device, 8))
    weight = torch.randn(k ** 3, 8, 5, generator=torch.Generator().manual_seed(1)).to(device)
    _assert_tile_matches_pairs(x, weight, fn, monkeypatch)


@pytest.mark.parametrize("kind", ["submanifold", "strided3", "transposed"])
def test_tile_layout_skips_offsets_no_centre_of_a_block_has(device, kind, monkeypatch):
    """A floor and a wall (planes of voxels): no block of centres has a partner off its plane, so
    the kernels skip those (offset, block) GEMMs, and still equal the pair layout."""
    grid = torch.stack(torch.meshgrid(torch.arange(36), torch.arange(36), indexing="ij"), -1).reshape(-1, 2)
    zeros = torch.zeros(len(grid), 1, dtype=torch.int64)
    floor = torch.cat([zeros, grid, zeros], 1)
    wall = torch.cat([zeros, grid[:, :1], zeros + 40, grid[:, 1:]], 1)
    coords = (torch.cat([floor, wall]) * torch.tensor([1, 2, 2, 2])).int()
    feats = torch.randn(len(coords), 8, generator=torch.Generator().manual_seed(6))
    x, k, fn = _conv_of(kind, sp.SparseTensor(feats.to(device), coords.to(device), 2))
    weight = torch.randn(k ** 3, 8, 6, generator=torch.Generator().manual_seed(7)).to(device)
    monkeypatch.setitem(spf.TILE_MIN_FILL, device.type, 0.0)
    out = fn(x, weight)
    kmap, = [m for m in x.manager.kernel_maps().values() if m.nbr is not None and m.volume == k ** 3]
    skipped = 1 - kmap.tile.active.float().mean().item()
    assert skipped > 0.3, skipped
    assert out.feats.shape[0] > tile_conv.TILE_ROWS
    _assert_tile_matches_pairs(x, weight, fn, monkeypatch)


@pytest.mark.parametrize("kind", ["submanifold", "strided2"])
def test_tile_layout_at_the_channel_limit(device, kind, monkeypatch):
    """MAX_CHANNELS in and out: the block's tiles must fit its shared memory (on CPU Warp's 256 KiB
    tile arena, on CUDA the SM's), so no kernel may keep one set of tiles per offset."""
    c = tile_conv.MAX_CHANNELS
    x, k, fn = _conv_of(kind, _voxels(device, c, seed=4))
    weight = torch.randn(k ** 3, c, c, generator=torch.Generator().manual_seed(5)).to(device) / c
    _assert_tile_matches_pairs(x, weight, fn, monkeypatch)


@pytest.mark.parametrize("dtype", [torch.float16, torch.bfloat16])
def test_tile_layout_low_precision(device, dtype, monkeypatch):
    x = _voxels(device, 16, seed=2)
    weight = torch.randn(27, 16, 8, generator=torch.Generator().manual_seed(3)).to(device) / 8
    fn = lambda a, w: sp.conv(a, w, 3)
    ref = _run(x, weight, fn, False, monkeypatch)
    low = _run(x.replace(x.feats.to(dtype)), weight.to(dtype), fn, True, monkeypatch)
    assert low[0].dtype == dtype
    # fp32 accumulation: only the inputs' and the outputs' rounding (bf16 eps 7.8e-3, fp16 9.8e-4)
    tol = 2e-2 if dtype == torch.bfloat16 else 3e-3
    for got, want in zip(low, ref):  # output, input gradient, weight gradient
        assert (got.float() - want).abs().max() <= tol * want.abs().max()


def test_tile_layout_is_chosen_only_where_it_applies(device, monkeypatch):
    x = _voxels(device, 4)
    kmap = x.manager.submanifold_map(x.coord_key, 3)
    fill = kmap.tile_fill
    monkeypatch.setitem(spf.TILE_MIN_FILL, device.type, fill)
    assert spf._layout(kmap, 4, 8, torch.float32, True) == "tile"
    assert spf._layout(kmap, 4, 8, torch.float16, False) == "tile"
    assert spf._layout(kmap, 4, tile_conv.MAX_CHANNELS + 1, torch.float32, True) != "tile"
    assert spf._layout(kmap, 4, 8, torch.float64, True) != "tile"
    identity = x.manager.submanifold_map(x.coord_key, 1)
    assert spf._layout(identity, 4, 8, torch.float32, True) == "pairs"
    monkeypatch.setitem(spf.TILE_MIN_FILL, device.type, fill * 1.01)  # a sparser map than asked for
    assert spf._layout(kmap, 4, 8, torch.float32, True) != "tile"
    monkeypatch.setitem(spf.TILE_MIN_FILL, device.type, None)
    assert spf._layout(kmap, 4, 8, torch.float32, True) != "tile"


def test_tile_table_sorts_centres_by_their_offsets_in_whole_blocks(device):
    x = _voxels(device, 4)
    kmap = x.manager.submanifold_map(x.coord_key, 3)
    table = kmap.tile
    rows = table.order.shape[0]
    assert all(t.dtype == torch.int32 for t in table)
    assert rows % tile_conv.TILE_ROWS == 0 and 0 < rows - kmap.n_out < tile_conv.TILE_ROWS
    order = table.order[:kmap.n_out].long()
    assert torch.equal(order.sort().values, torch.arange(kmap.n_out, device=device))  # a permutation
    assert bool((table.order[kmap.n_out:] == -1).all())
    assert torch.equal(table.nbr[:, :kmap.n_out], kmap.nbr[:, order])
    assert bool((table.nbr[:, kmap.n_out:] == -1).all())
    masks = ((table.nbr[:, :kmap.n_out] >= 0).long() << torch.arange(27, device=device).view(-1, 1)).sum(0)
    assert bool((masks[1:] >= masks[:-1]).all())  # sorted by which offsets have a partner
    blocks = table.nbr.view(27, -1, tile_conv.TILE_ROWS)
    assert torch.equal(table.active, (blocks >= 0).any(2).int())
    assert kmap.tile_fill == pytest.approx(kmap.n_pairs / (int(table.active.sum()) * tile_conv.TILE_ROWS))
    assert kmap.tile is table  # built once


def test_tile_kernels_reject_what_they_cannot_run(device):
    r = tile_conv.TILE_ROWS
    table = tile_conv.TileTable(torch.full((r,), -1, dtype=torch.int32, device=device),
                                torch.full((27, r), -1, dtype=torch.int32, device=device),
                                torch.ones(27, 1, dtype=torch.int32, device=device))
    src = torch.zeros(3, 4, device=device)
    w = torch.zeros(27, 4, 4, device=device)
    with pytest.raises(ValueError, match="channels"):
        tile_conv.gather_conv(src.double(), w.double(), table, 3)
    with pytest.raises(ValueError, match="whole blocks"):
        tile_conv.gather_conv(src, w, table._replace(nbr=table.nbr[:, :5]), 3)
    with pytest.raises(ValueError, match="active must be"):
        tile_conv.gather_conv(src, w, table._replace(active=table.active[:5]), 3)
    with pytest.raises(ValueError, match="must be int32"):
        tile_conv.gather_conv(src, w, table._replace(active=table.active.long()), 3)
    with pytest.raises(ValueError, match="must match"):
        tile_conv.scatter_conv(src, w.half(), table, 3)
    with pytest.raises(ValueError, match="must match"):
        tile_conv.weight_grad(src, src.half(), table, True)

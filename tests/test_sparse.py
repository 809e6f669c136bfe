"""kernels.sparse against dense torch references (conv3d / conv_transpose3d / max_pool3d on a
small grid holding the sparse voxels of several batch items), python-set / dict / numpy
references for coordinates, union-add and BEV, and gradcheck in float64."""
import contextlib
import io
import itertools

import numpy as np
import pytest
import torch
import torch.nn.functional as F

import kernels.sparse as sp
import kernels.sparse.functional as spf
import kernels.sparse.tensor as sp_tensor

B, G = 2, 6  # batch items, dense grid cells per axis


@pytest.fixture(params=["pairs", "padded", "gather"])
def path(request, monkeypatch):
    """Runs a conv test with each feature layout (pair lists / padded neighbour table / blocks
    gathered through the output side's table, whose input gradient is its mirrored forward on
    submanifold maps and the pair path's elsewhere), for inference and gradients alike."""
    limit = 1 << 62 if request.param == "padded" else 0
    fill = 0.0 if request.param == "gather" else None
    monkeypatch.setattr(spf, "PADDED_MAX_ELEMENTS", {"cpu": (limit, limit), "cuda": (limit, limit)})
    monkeypatch.setattr(spf, "GATHER_MIN_FILL", {"cpu": (fill,) * 3, "cuda": (fill,) * 3})
    monkeypatch.setattr(spf, "PADDED_MIN_INPUT_FILL", {"cpu": (None,) * 2, "cuda": (None,) * 2})
    monkeypatch.setattr(spf, "_GATHER_BLOCK_ELEMENTS", {"cpu": 100, "cuda": 100})  # several blocks on tiny grids
    return request.param


def random_sparse(device, channels, stride=1, dim=3, occupancy=0.35, seed=0, dtype=torch.float64,
                  grid=G):
    """Random voxels of a B x grid^dim grid, in random order; coords are grid index * stride."""
    gen = torch.Generator().manual_seed(seed)
    occ = torch.rand((B,) + (grid,) * dim, generator=gen) < occupancy
    idx = occ.nonzero().to(torch.int32)
    idx = idx[torch.randperm(idx.shape[0], generator=gen)]
    idx[:, 1:] *= stride
    feats = torch.randn(idx.shape[0], channels, generator=gen, dtype=dtype)
    return feats.to(device), idx.to(device)


def to_dense(feats, coords, stride, size, fill=0.0):
    """[N, C] at coords -> dense [B, C, size, ...] with grid index coords / stride."""
    dim = coords.shape[1] - 1
    dense = torch.full((B, feats.shape[1]) + (size,) * dim, fill, dtype=feats.dtype)
    dense[index(coords, stride)] = feats.detach().cpu()
    return dense


def index(coords, stride, shift=0):
    c = coords.cpu().long()
    cols = [c[:, 0], slice(None)] + [torch.div(c[:, a], stride, rounding_mode="floor") + shift
                                     for a in range(1, c.shape[1])]
    return tuple(cols)


def expected_down(coords, step):
    down = {(r[0],) + tuple((v // step) * step for v in r[1:]) for r in coords.cpu().tolist()}
    return sorted(down)


def dense_conv(dim):
    return F.conv3d if dim == 3 else F.conv2d


# ------------------------------------------------------------------ submanifold and strided conv

@pytest.mark.parametrize("dim", [3, 2])
@pytest.mark.parametrize("kernel_size", [1, 2, 3, 5])
@pytest.mark.parametrize("tensor_stride", [1, 2])
def test_submanifold_conv_matches_dense(device, path, dim, kernel_size, tensor_stride):
    feats, coords = random_sparse(device, 3, tensor_stride, dim)
    x = sp.SparseTensor(feats, coords, tensor_stride)
    conv = (sp.Conv3d if dim == 3 else sp.Conv2d)(3, 4, kernel_size, bias=True).double().to(device)
    with torch.no_grad():
        conv.bias.normal_()
        y = conv(x)
    assert torch.equal(y.coords, coords) and y.stride == tensor_stride
    dense = to_dense(feats, coords, tensor_stride, G)
    if kernel_size % 2:
        ref = dense_conv(dim)(dense, sp.kernel_to_dense(conv.kernel.cpu().detach(), dim),
                              conv.bias.cpu().detach().reshape(-1), padding=kernel_size // 2)
    else:  # even kernels read offsets 0..k-1
        ref = dense_conv(dim)(F.pad(dense, (0, kernel_size - 1) * dim),
                              sp.kernel_to_dense(conv.kernel.cpu().detach(), dim),
                              conv.bias.cpu().detach().reshape(-1))
    torch.testing.assert_close(y.feats.cpu(), ref[index(coords, tensor_stride)],
                               rtol=1e-12, atol=1e-12)


def test_relu_flag_equals_relu_of_the_output(device, path):
    """``relu=True`` (fused into the GEMM where the layout allows) gives relu(conv(x)), with and
    without bias, for submanifold, strided, generative and transposed convs; with autograd too."""
    feats, coords = random_sparse(device, 3, 2, seed=5)
    gen = torch.Generator().manual_seed(5)
    x = sp.SparseTensor(feats, coords, 2)
    down = spf.conv(x, torch.randn(8, 3, 4, generator=gen, dtype=torch.float64).to(device), 2, 2)
    cases = [(spf.conv, x, 27, 3, 4, dict(kernel_size=3)),
             (spf.conv, x, 8, 3, 5, dict(kernel_size=2, stride=2)),
             (spf.conv_transpose, down, 27, 4, 3, dict(kernel_size=3, stride=2, generative=True)),
             (spf.conv_transpose, down, 8, 4, 3, dict(kernel_size=2, stride=2))]
    for op, src, volume, c_in, c_out, geometry in cases:
        weight = torch.randn(volume, c_in, c_out, generator=gen, dtype=torch.float64).to(device)
        for bias in (None, torch.randn(1, c_out, generator=gen, dtype=torch.float64).to(device)):
            with torch.no_grad():
                ref = torch.relu(op(src, weight, bias=bias, **geometry).feats)
                got = op(src, weight, bias=bias, relu=True, **geometry).feats
            assert bool((ref == 0).any()) and bool((ref > 0).any())
            torch.testing.assert_close(got, ref, rtol=1e-12, atol=1e-12)
            leaf = weight.clone().requires_grad_(True)
            op(src, leaf, bias=bias, relu=True, **geometry).feats.sum().backward()
            leaf_ref = weight.clone().requires_grad_(True)
            torch.relu(op(src, leaf_ref, bias=bias, **geometry).feats).sum().backward()
            torch.testing.assert_close(leaf.grad, leaf_ref.grad, rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("dim", [3, 2])
@pytest.mark.parametrize("kernel_size", [1, 2, 3])
@pytest.mark.parametrize("tensor_stride", [1, 2])
def test_strided_conv_matches_dense(device, path, dim, kernel_size, tensor_stride):
    feats, coords = random_sparse(device, 3, tensor_stride, dim, seed=1)
    x = sp.SparseTensor(feats, coords, tensor_stride)
    conv = (sp.Conv3d if dim == 3 else sp.Conv2d)(3, 5, kernel_size, stride=2).double().to(device)
    with torch.no_grad():
        y = conv(x)
    step = 2 * tensor_stride
    assert y.stride == step
    assert [tuple(r) for r in y.coords.cpu().tolist()] == expected_down(coords, step)
    ref = dense_conv(dim)(to_dense(feats, coords, tensor_stride, G),
                          sp.kernel_to_dense(conv.kernel.cpu().detach(), dim), stride=2,
                          padding=kernel_size // 2 if kernel_size % 2 else 0)
    torch.testing.assert_close(y.feats.cpu(), ref[index(y.coords, step)], rtol=1e-12, atol=1e-12)


# ------------------------------------------------------------------ transposed convs

@pytest.mark.parametrize("kernel_size", [1, 2, 3])
@pytest.mark.parametrize("tensor_stride", [1, 2])
@pytest.mark.parametrize("stride", [1, 2])
def test_transposed_conv_onto_known_coords_matches_dense(device, path, kernel_size, tensor_stride,
                                                         stride):
    feats, coords = random_sparse(device, 2, tensor_stride, seed=2)
    fine = sp.SparseTensor(feats, coords, tensor_stride)
    coarse = sp.Conv3d(2, 3, 3, stride=2).double().to(device)(fine) if stride == 2 else fine
    coarse = coarse.replace(torch.randn(len(coarse), 3, dtype=torch.float64, device=device))
    up = sp.ConvTranspose3d(3, 2, kernel_size, stride=stride).double().to(device)
    with torch.no_grad():
        y = up(coarse)
    assert y.coord_key == fine.coord_key and torch.equal(y.coords, coords)
    assert y.stride == tensor_stride
    ref = F.conv_transpose3d(to_dense(coarse.feats, coarse.coords, stride * tensor_stride,
                                      G // stride),
                             sp.kernel_to_dense(up.kernel.cpu().detach(), 3, transposed=True),
                             stride=stride)
    ref = F.pad(ref, (0, G) * 3)  # cells past the dense output hold no contribution
    shift = kernel_size // 2 if kernel_size % 2 else 0
    torch.testing.assert_close(y.feats.cpu(), ref[index(coords, tensor_stride, shift)],
                               rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("kernel_size", [2, 3])
@pytest.mark.parametrize("out_stride", [1, 2])
def test_generative_transposed_conv(device, path, kernel_size, out_stride):
    in_stride = 2 * out_stride
    feats, coords = random_sparse(device, 3, in_stride, occupancy=0.2, seed=3, grid=4)
    x = sp.SparseTensor(feats, coords, in_stride)
    up = sp.ConvTranspose3d(3, 2, kernel_size, stride=2, generative=True).double().to(device)
    with torch.no_grad():
        y = up(x)
    assert y.stride == out_stride
    offsets = sp.kernel_offsets(kernel_size, 3, out_stride, "cpu").tolist()
    expected = sorted({(r[0], r[1] + o[0], r[2] + o[1], r[3] + o[2])
                       for r in coords.cpu().tolist() for o in offsets})
    assert [tuple(r) for r in y.coords.cpu().tolist()] == expected
    ref = F.conv_transpose3d(to_dense(feats, coords, in_stride, 4),
                             sp.kernel_to_dense(up.kernel.cpu().detach(), 3, transposed=True),
                             stride=2)
    shift = kernel_size // 2 if kernel_size % 2 else 0
    torch.testing.assert_close(y.feats.cpu(), ref[index(y.coords, out_stride, shift)],
                               rtol=1e-12, atol=1e-12)


def test_transposed_maps_full_on_their_input_side_take_the_padded_layout_in_training(monkeypatch):
    """functional.PADDED_MIN_INPUT_FILL: a generative map (every offset of every input is an
    output) runs padded when it needs a gradient, whatever the size limit; a transposed map onto
    known coordinates, filled less, and inference keep the other rules (here: the pair path)."""
    monkeypatch.setattr(spf, "PADDED_MAX_ELEMENTS", {"cpu": (0, 0)})
    monkeypatch.setattr(spf, "GATHER_MIN_FILL", {"cpu": (None,) * 3})
    monkeypatch.setattr(spf, "TILE_MIN_FILL", {"cpu": None})
    monkeypatch.setattr(spf, "PADDED_MIN_INPUT_FILL", {"cpu": (0.8, None)})
    feats, coords = random_sparse("cpu", 2, 2, seed=5)
    coarse = sp.SparseTensor(feats, coords, 2)
    manager = coarse.manager
    _, generative = manager.generative(coarse.coord_key, 2, 2)
    fine_key = manager.register(random_sparse("cpu", 2, seed=6)[1], 1)
    onto_known = manager.transposed_map(coarse.coord_key, fine_key, 3)
    for kernel_map in (generative, onto_known):
        assert not kernel_map.centre_is_out
    assert generative.n_pairs == generative.volume * generative.n_in
    assert onto_known.n_pairs < 0.8 * onto_known.volume * onto_known.n_in
    for dtype in (torch.float32, torch.float16):
        assert spf._layout(generative, 8, 8, dtype, needs_grad=True) == "padded"
        assert spf._layout(generative, 8, 8, dtype, needs_grad=False) == "pairs"
        assert spf._layout(onto_known, 8, 8, dtype, needs_grad=True) == "pairs"


def test_transposed_conv_target_and_errors(device):
    feats, coords = random_sparse(device, 2, seed=4)
    x = sp.SparseTensor(feats, coords)
    down = sp.Conv3d(2, 2, 2, stride=2).double().to(device)(x)
    up = sp.ConvTranspose3d(2, 2, 3, stride=2).double().to(device)
    assert up(down, target=x).coord_key == x.coord_key
    with pytest.raises(ValueError, match="stride"):
        up(x)  # tensor stride 1 cannot go to stride 1/2
    lone = sp.SparseTensor(down.feats.detach(), down.coords.clone(), 2)
    with pytest.raises(ValueError, match="no coordinate set"):
        up(lone)


@pytest.mark.parametrize("stride", [1, 2])
def test_conv_adds_a_residual_before_its_relu(device, path, stride):
    # relu(conv(x) + bias + residual): in inference the residual and bias are one addend of the
    # GEMM (a row each, sliced per block in the gather layout); with gradients the sum follows
    # the conv's Function and the gradient reaches the residual; a residual on other voxels is a
    # union-add, as ``+``
    feats, coords = random_sparse(device, 4, seed=13)
    x = sp.SparseTensor(feats, coords)
    conv = sp.Conv3d(4, 6, 3, stride=stride, bias=True).double().to(device)
    with torch.no_grad():
        conv.bias.normal_()
        plain = conv(x)
    gen = torch.Generator().manual_seed(14)
    extra = torch.randn(plain.feats.shape, generator=gen, dtype=torch.float64).to(device)
    with torch.no_grad():
        got = conv.run(x, conv.kernel, conv.bias, relu=True, residual=plain.replace(extra))
    assert got.coord_key == plain.coord_key
    torch.testing.assert_close(got.feats, torch.relu(plain.feats + extra))
    grads = []
    for fused in (True, False):
        r = extra.clone().requires_grad_(True)
        conv.kernel.grad = None
        if fused:
            y = conv.run(x, conv.kernel, conv.bias, relu=True, residual=plain.replace(r)).feats
        else:
            y = torch.relu(conv(x).feats + r)
        (y * torch.arange(1.0, 7.0, dtype=torch.float64, device=device)).sum().backward()
        grads.append((y.detach(), r.grad, conv.kernel.grad))
    assert grads[0][1].abs().sum() > 0
    for a, b in zip(*grads):
        torch.testing.assert_close(a, b)
    if stride == 1:  # other voxels (a subset, in another manager): the union-add's voxels
        other = sp.SparseTensor(extra[:30], plain.coords[:30])
        with torch.no_grad():
            got = conv.run(x, conv.kernel, conv.bias, relu=True, residual=other)
            want = plain + other
        assert torch.equal(got.coords, want.coords)
        torch.testing.assert_close(got.feats, torch.relu(want.feats))
    with pytest.raises(ValueError, match="the residual has 5 channels, the conv's output 6"):
        conv.run(x, conv.kernel, conv.bias, residual=plain.replace(extra[:, :5]))


# ------------------------------------------------------------------ pooling

@pytest.mark.parametrize("kernel_size,stride", [(2, 2), (3, 2), (3, 1), (1, 2)])
@pytest.mark.parametrize("tensor_stride", [1, 2])
def test_max_pool_matches_dense(device, path, kernel_size, stride, tensor_stride):
    feats, coords = random_sparse(device, 3, tensor_stride, seed=5)
    y = sp.MaxPool3d(kernel_size, stride)(sp.SparseTensor(feats, coords, tensor_stride))
    step = stride * tensor_stride
    assert [tuple(r) for r in y.coords.cpu().tolist()] == (
        expected_down(coords, step) if stride > 1 else [tuple(r) for r in coords.cpu().tolist()])
    dense = to_dense(feats, coords, tensor_stride, G, fill=-float("inf"))
    pad = kernel_size // 2 if kernel_size % 2 else 0
    ref = F.max_pool3d(dense, kernel_size, stride, padding=pad)[index(y.coords, step)]
    ref = torch.where(torch.isinf(ref), torch.zeros_like(ref), ref)  # kernel 1: empty window -> 0
    torch.testing.assert_close(y.feats.cpu(), ref, rtol=0, atol=0)


def _pairs_max_pool_layout(monkeypatch, device):
    """Max pools of this test off the padded layout (the one the Warp window kernels stand in for)."""
    monkeypatch.setitem(spf.PADDED_MAX_ELEMENTS, device.type, (0, 0))
    monkeypatch.setitem(spf.GATHER_MIN_FILL, device.type, (None,) * 3)
    monkeypatch.setitem(spf.MMA_MIN_FILL, device.type, (None, None))


@pytest.mark.parametrize("tensor_stride", [1, 2])
def test_warp_max_pool_matches_the_pairs_way(device, monkeypatch, tensor_stride):
    # non-overlapping windows (2x2x2, stride 2) on the Warp kernels: the same max as the pairs
    # way and, with every window's max a single input (random fp32 feats: no ties), the same
    # gradient; a 3x3x3 stride-2 pool (overlapping windows) keeps the pairs way
    from kernels.sparse import pooling
    _pairs_max_pool_layout(monkeypatch, device)
    calls = []
    window_max = pooling.window_max
    monkeypatch.setattr(pooling, "window_max", lambda *a: calls.append(1) or window_max(*a))
    feats, coords = random_sparse(device, 5, tensor_stride, dtype=torch.float32, seed=12)
    weights = torch.arange(1.0, 6.0, device=device)
    outs = []
    for warp in (False, True):
        monkeypatch.setitem(spf.WARP_MAX_POOL, device.type, warp)
        f = feats.clone().requires_grad_(True)
        y = sp.max_pool(sp.SparseTensor(f, coords, tensor_stride), 2, 2)
        (y.feats * weights).sum().backward()
        outs.append((y.coords, y.feats.detach(), f.grad))
        sp.max_pool(sp.SparseTensor(f, coords, tensor_stride), 3, 2)
    assert len(calls) == 1  # the Warp run's 2x2x2 pool only
    assert outs[1][2].abs().sum() > 0
    for a, b in zip(*outs):
        assert torch.equal(a, b)


def test_warp_max_pool_sends_a_tied_windows_gradient_to_its_first_input(device, monkeypatch):
    # MinkowskiEngine's rule: three voxels of one 2x2x2 window tie at the max; the first in offset
    # order (x fastest: (0,0,0), then (1,0,0), then (0,1,0)) gets the whole gradient (torch's
    # scatter_reduce would share it in thirds); fp16 and fp32 alike
    _pairs_max_pool_layout(monkeypatch, device)
    monkeypatch.setitem(spf.WARP_MAX_POOL, device.type, True)
    coords = torch.tensor([[0, 0, 1, 0], [0, 1, 0, 0], [0, 0, 0, 0], [0, 1, 1, 1]], dtype=torch.int32)
    for dtype in (torch.float32, torch.float16):
        f = torch.tensor([[2.0], [2.0], [2.0], [-1.0]], dtype=dtype, device=device).requires_grad_(True)
        y = sp.max_pool(sp.SparseTensor(f, coords.to(device)), 2, 2)
        (y.feats.float() * 3.0).sum().backward()
        assert y.feats.tolist() == [[2.0]]
        assert f.grad.float().flatten().tolist() == [0.0, 0.0, 3.0, 0.0]


@pytest.mark.parametrize("dtype,small", [(torch.bfloat16, 2.0 ** -8), (torch.float16, 2.0 ** -11)])
@pytest.mark.parametrize("transposed", [False, True])
def test_16bit_convs_sum_in_fp32(device, path, dtype, small, transposed, monkeypatch):
    # on a solid 4^3 block with unit feats, a 3x3x3 kernel of 1 at the centre and `small` (half
    # an ulp of 1) elsewhere gives an inner voxel 1 + 26 * small, exact in 16 bits; summing in 16
    # bits would round 1 + small back to 1 at every step and return 1 (one pair block per offset:
    # a single CPU index_add_ sums its own rows in fp32; CUDA's atomics add one row at a time)
    monkeypatch.setitem(spf._BLOCK_ELEMENTS, device.type, 1)
    grid = torch.stack(torch.meshgrid(*[torch.arange(4)] * 3, indexing="ij"), -1).reshape(-1, 3)
    coords = torch.cat([torch.zeros(len(grid), 1, dtype=torch.long), grid], 1).to(torch.int32)
    x = sp.SparseTensor(torch.ones(len(coords), 1, dtype=dtype, device=device), coords.to(device))
    weight = torch.full((27, 1, 1), small, dtype=dtype, device=device)
    weight[13] = 1.0  # the centre offset
    y = sp.conv_transpose(x, weight, 3) if transposed else sp.conv(x, weight, 3)
    inner = ((y.coords[:, 1:] >= 1) & (y.coords[:, 1:] <= 2)).all(1)
    assert y.feats.dtype == dtype and inner.sum() == 8
    assert torch.equal(y.feats[inner, 0].float().cpu(), torch.full((8,), 1 + 26 * small))


@pytest.mark.parametrize("dtype,small", [(torch.float16, 2.0 ** -11), (torch.bfloat16, 2.0 ** -8)])
def test_16bit_gather_layout_weight_gradient_sums_in_fp32(device, dtype, small, monkeypatch):
    # the gather layout's weight gradient adds one block's product at a time: on a solid 4^3 block
    # of unit 16-bit feats with one output gradient of 1 and 63 of `small` (half an ulp of 1), the
    # centre offset's gradient is 1 + 63 * small; summed in 16 bits over one-row blocks it would
    # stay 1
    monkeypatch.setitem(spf.GATHER_MIN_FILL, device.type, (0.0,) * 3)
    monkeypatch.setitem(spf._GATHER_BLOCK_ELEMENTS, device.type, 1)  # one row a block
    grid = torch.stack(torch.meshgrid(*[torch.arange(4)] * 3, indexing="ij"), -1).reshape(-1, 3)
    coords = torch.cat([torch.zeros(len(grid), 1, dtype=torch.long), grid], 1).to(torch.int32)
    x = sp.SparseTensor(torch.ones(len(coords), 1, dtype=dtype, device=device), coords.to(device))
    weight = torch.zeros(27, 1, 1, device=device, requires_grad=True)  # fp32, as a module's
    y = sp.conv(x, weight, 3)
    grad_out = torch.full((len(coords), 1), small, dtype=dtype, device=device)
    grad_out[0] = 1.0
    y.feats.backward(grad_out)
    assert weight.grad[13, 0, 0].item() == 1 + 63 * small


# ------------------------------------------------------------------ gradients

def _gradcheck(fn, *inputs):
    # nondet_tol: CUDA index_add_ / scatter use atomics, so two backward passes may differ in the
    # last bits (float64)
    assert torch.autograd.gradcheck(fn, inputs, eps=1e-6, atol=1e-8, rtol=1e-6, nondet_tol=1e-12)


@pytest.mark.parametrize("kind", ["sub3", "sub2", "strided3", "strided1", "transposed3",
                                  "generative3", "generative2"])
def test_conv_gradcheck(device, path, kind):
    feats, coords = random_sparse(device, 3, 2, occupancy=0.2, seed=6, grid=4)
    x = sp.SparseTensor(feats, coords, 2)
    k = int(kind[-1])
    weight = torch.randn(k ** 3, 3, 2, dtype=torch.float64, device=device, requires_grad=True)
    f = feats.clone().requires_grad_(True)
    if kind.startswith("sub"):
        fn = lambda a, w: sp.conv(x.replace(a), w, k).feats
    elif kind.startswith("strided"):
        fn = lambda a, w: sp.conv(x.replace(a), w, k, stride=2).feats
    elif kind.startswith("transposed"):  # back onto x's coords from its stride-4 pooled set
        coarse = sp.max_pool(x, 2, 2)
        f = torch.randn(len(coarse), 3, dtype=torch.float64, device=device, requires_grad=True)
        fn = lambda a, w: sp.conv_transpose(coarse.replace(a), w, k, 2).feats
    else:
        fn = lambda a, w: sp.conv_transpose(x.replace(a), w, k, 2, generative=True).feats
    _gradcheck(fn, f, weight)


def test_max_pool_union_bev_gradcheck(device):
    feats, coords = random_sparse(device, 2, occupancy=0.3, seed=7, grid=4)
    x = sp.SparseTensor(feats, coords)
    f = feats.clone().requires_grad_(True)
    _gradcheck(lambda a: sp.max_pool(x.replace(a), 2, 2).feats, f)
    _gradcheck(lambda a: x.replace(a).to_bev().feats, f)
    feats2, coords2 = random_sparse(device, 2, occupancy=0.3, seed=8, grid=4)
    y = sp.SparseTensor(feats2, coords2, manager=x.manager)
    g = feats2.clone().requires_grad_(True)
    _gradcheck(lambda a, b: (x.replace(a) + y.replace(b)).feats, f, g)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float16])
def test_non_overlapping_max_pool_has_torchs_scatter_reduce_gradient(device, dtype, monkeypatch):
    # the pair path's 2x2x2 stride-2 max pool reduces each input where it lies and routes the
    # gradient through row gathers (functional._WindowMax): the same bits as autograd through
    # torch's scatter_reduce "amax", ties included (ReLU zeros: a window's max shared by several
    # inputs, and the zero the reduction starts from counted once where the max is 0); the Warp
    # kernels' way (first input takes a tied gradient) is off here
    monkeypatch.setitem(spf.PADDED_MAX_ELEMENTS, device.type, (0, 0))
    monkeypatch.setitem(spf.WARP_MAX_POOL, device.type, False)
    feats, coords = random_sparse(device, 8, dtype=torch.float32, seed=11)
    feats = torch.where(torch.rand_like(feats) < 0.5, feats.relu(), feats).to(dtype)
    x = sp.SparseTensor(feats, coords)
    probe = torch.linspace(-1, 2, 8, device=device).to(dtype)
    f = feats.clone().requires_grad_(True)
    out = sp.max_pool(x.replace(f), 2, 2)
    (out.feats * probe).sum().backward()
    kernel_map = x.manager.strided_map(x.coord_key, x.manager.downsample(x.coord_key, 2), 2)
    in_idx, out_idx = kernel_map.all_pairs()
    window = torch.full((len(feats),), kernel_map.n_out, dtype=torch.int64, device=device)
    window[in_idx] = out_idx
    g = feats.clone().requires_grad_(True)
    want = g.new_zeros(kernel_map.n_out + 1, 8).scatter_reduce(
        0, window.unsqueeze(1).expand(-1, 8), g, "amax", include_self=False)[:kernel_map.n_out]
    (want * probe).sum().backward()
    assert bool((want == 0).any()) and bool((f.grad.abs() > 0).any())
    assert torch.equal(out.feats, want) and torch.equal(f.grad, g.grad)


# ------------------------------------------------------------------ union-add, cat, BEV

def test_union_add_matches_dict(device):
    fa, ca = random_sparse(device, 3, 2, seed=9)
    fb, cb = random_sparse(device, 3, 2, seed=10)
    a = sp.SparseTensor(fa, ca, 2)
    b = sp.SparseTensor(fb, cb, 2, manager=a.manager)
    out = a + b
    ref = {}
    for c, v in itertools.chain(zip(ca.cpu().tolist(), fa.cpu()), zip(cb.cpu().tolist(), fb.cpu())):
        ref[tuple(c)] = ref.get(tuple(c), 0) + v
    got = {tuple(c): v for c, v in zip(out.coords.cpu().tolist(), out.feats.cpu())}
    assert got.keys() == ref.keys() and len(out) == len(ref)
    for c in ref:
        torch.testing.assert_close(got[c], ref[c], rtol=0, atol=1e-15)
    assert torch.equal(out.coords[:len(ca)], ca)  # a's voxels first
    assert out.stride == 2 and out.manager is a.manager
    # same coordinates: plain add, same coordinate set
    same = a + a.replace(fa * 2)
    assert same.coord_key == a.coord_key
    torch.testing.assert_close(same.feats, fa * 3)
    # tensors of two managers still union-add
    c = sp.SparseTensor(fb, cb, 2)
    torch.testing.assert_close((a + c).feats, out.feats)
    with pytest.raises(ValueError, match="strides"):
        a + sp.SparseTensor(fb, cb, 1)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float16, torch.bfloat16])
def test_warp_union_add_matches_the_index_add_way(device, dtype, monkeypatch):
    # rows.add_rows (a copy of a, then b's rows added without atomics) against cat + index_add_:
    # the same bits forward (each overlapping row one rounded sum) and the same gradients
    fa, ca = random_sparse(device, 6, 2, seed=9, dtype=torch.float32)
    fb, cb = random_sparse(device, 6, 2, seed=10, dtype=torch.float32)
    results = {}
    for warp in (True, False):
        monkeypatch.setitem(sp_tensor.WARP_UNION_ADD, device.type, warp)
        a_feats = fa.to(dtype).requires_grad_(True)
        b_feats = fb.to(dtype).requires_grad_(True)
        a = sp.SparseTensor(a_feats, ca, 2)
        out = a + sp.SparseTensor(b_feats, cb, 2, manager=a.manager)
        probe = torch.randn(out.feats.shape, generator=torch.Generator().manual_seed(3)).to(device, dtype)
        (out.feats * probe).sum().backward()
        results[warp] = (out.feats.detach(), a_feats.grad, b_feats.grad)
    shared = {tuple(r) for r in ca.tolist()} & {tuple(r) for r in cb.tolist()}
    assert 0 < len(shared) < len(cb)  # rows added to a's and new rows alike
    for got, want in zip(results[True], results[False]):
        assert got.dtype == dtype and torch.equal(got, want)


def test_cat_and_replace(device):
    feats, coords = random_sparse(device, 3, seed=11)
    x = sp.SparseTensor(feats, coords)
    y = sp.Conv3d(3, 2, 3).double().to(device)(x)
    z = sp.cat([x, y])
    assert z.feats.shape == (len(x), 5) and z.coord_key == x.coord_key
    torch.testing.assert_close(z.feats, torch.cat([feats, y.feats], 1))
    other = sp.SparseTensor(feats, coords.clone())
    with pytest.raises(ValueError, match="same coordinates"):
        sp.cat([x, other])
    with pytest.raises(ValueError, match="rows"):
        x.replace(feats[:-1])


def test_to_bev_matches_numpy_groupby(device):
    feats, coords = random_sparse(device, 4, 2, seed=12)
    x = sp.SparseTensor(feats, coords, 2)
    bev = x.to_bev()
    c = coords.cpu().numpy()
    cols, inverse = np.unique(c[:, :3], axis=0, return_inverse=True)
    inverse = inverse.reshape(-1)
    means = np.stack([feats.cpu().numpy()[inverse == i].mean(0) for i in range(len(cols))])
    np.testing.assert_array_equal(bev.coords.cpu().numpy(), cols)
    np.testing.assert_allclose(bev.feats.cpu().numpy(), means, rtol=1e-12, atol=1e-12)
    np.testing.assert_array_equal(bev.inverse.cpu().numpy(), inverse)
    assert bev.dimension == 2 and bev.stride == 2 and bev.inverse.dtype == torch.int64
    assert bev.batch_size == B
    # a 2D conv runs on it
    assert sp.Conv2d(4, 3, 3).double().to(device)(bev).feats.shape == (len(cols), 3)


# ------------------------------------------------------------------ caching, modules, dtypes

def test_kernel_map_cached_and_shared(device):
    feats, coords = random_sparse(device, 3, seed=13)
    x = sp.SparseTensor(feats, coords)
    c1 = sp.Conv3d(3, 3, 3).double().to(device)
    c2 = sp.Conv3d(3, 3, 3).double().to(device)
    manager = x.manager
    y = c1(x)
    misses = manager.misses
    c2(y)  # same coordinate set: the map of c1 is reused
    assert manager.misses == misses and manager.hits == 1
    kmap = manager.submanifold_map(x.coord_key, 3)
    assert manager.submanifold_map(y.coord_key, 3) is kmap
    # a ResNet downsample: k3 s2 and k1 s2 land on one coordinate set, so '+' is a plain add
    a = sp.Conv3d(3, 4, 3, stride=2).double().to(device)(x)
    b = sp.Conv3d(3, 4, 1, stride=2).double().to(device)(x)
    assert a.coord_key == b.coord_key
    # a second forward builds nothing new
    misses = manager.misses
    c1(x), sp.Conv3d(3, 4, 3, stride=2).double().to(device)(x)
    assert manager.misses == misses
    maps = manager.kernel_maps()  # the submanifold map and the two strided ones, nothing else
    assert sorted(name[0] for name in maps) == ["strided", "strided", "sub"]
    assert maps[("sub", x.coord_key, 3)] is kmap


class _PlanNet(torch.nn.Module):
    """Strided conv, submanifold conv, generative transposed conv, union-add, BEV projection:
    every kind of structure a coordinate manager caches."""

    def __init__(self):
        super().__init__()
        self.down = sp.Conv3d(3, 4, 3, stride=2)
        self.conv = sp.Conv3d(4, 4, 3)
        self.up = sp.ConvTranspose3d(4, 3, 3, stride=2, generative=True)
        self.bev = sp.Conv2d(3, 2, 3)

    def forward(self, x):
        y = self.conv(self.down(x))
        return self.bev((x + self.up(y)).to_bev()).feats


def test_build_plan_replays_a_forward(device):
    """A manager that builds another's plan first serves the whole forward from its cache, and the
    forward computes exactly what it computes without the plan; a plan of another input stops."""
    net = _PlanNet().double().to(device)
    first = sp.SparseTensor(*random_sparse(device, 3, seed=21))
    net(first).sum().backward()
    plan = first.manager.plan
    assert sorted({name[0] for name, _ in plan}) == ["bev", "derive", "down", "generative",
                                                     "strided", "sub", "union"]
    feats, coords = random_sparse(device, 3, seed=22)
    planned = sp.SparseTensor(feats, coords)
    assert planned.manager.build_plan(plan, derive=True) == len(plan)
    # the plan holds what the forward and backward derived, the replay derives it again
    assert [name for name, _ in planned.manager.plan] == [name for name, _ in plan]
    misses = planned.manager.misses
    out = net(planned)
    out.sum().backward()
    assert planned.manager.misses == misses  # nothing left to build in the forward
    assert len(planned.manager.plan) == len(plan)  # nor to derive in it or its backward
    # without derive the maps are built and their layouts left to the convs, which record them;
    # the counts of maps built before the first conv are read back once, for all of them
    lazy = sp.SparseTensor(feats, coords)
    assert lazy.manager.build_plan(plan) == len(plan)
    assert not any(name[0] == "derive" for name, _ in lazy.manager.plan)
    net(lazy).sum().backward()
    derived = [name for name, _ in lazy.manager.plan if name[0] == "derive"]
    assert [name for name in derived if name[1] != "counts"] == [
        name for name, _ in plan if name[0] == "derive" and name[1] != "counts"]
    assert sum(name[1] == "counts" for name in derived) == 1
    unplanned = net(sp.SparseTensor(feats, coords))
    if device.type == "cpu":
        assert torch.equal(out, unplanned)
    else:  # CUDA's index_add_ atomics sum in a varying order: on an H200 the same forward run
        # twice (fp64) differed by 2.2e-16
        torch.testing.assert_close(out, unplanned, rtol=0, atol=1e-12)
    # an input at another tensor stride: the first entry names a set it lacks, nothing is built
    other = sp.SparseTensor(*random_sparse(device, 3, stride=2, seed=23), stride=2)
    assert other.manager.build_plan(plan) == 0 and other.manager.misses == 0


def test_batch_counts_are_read_once_recorded_and_replayed(device, no_device_waits):
    """A set's rows per batch item, read back once (zeros past its last item with rows, cut at
    ``batch_size``) and recorded in the plan; a manager that builds the plan with ``derive`` has
    them before anyone asks, so asking then waits for nothing."""
    feats, coords = random_sparse(device, 3, seed=27)
    keep = coords[:, 0] != B - 1  # the last item has no rows
    x = sp.SparseTensor(feats[keep], coords[keep])
    down = sp.Conv3d(3, 3, 3, stride=2).double().to(device)(x)
    want = [int((down.coords[:, 0] == b).sum()) for b in range(B + 1)]
    assert want[0] > 0 and want[-2:] == [0, 0] and down.batch_counts(B + 1) == tuple(want)
    assert down.batch_counts(1) == tuple(want[:1])
    assert [name for name, _ in x.manager.plan].count(("batch_counts", down.coord_key)) == 1
    again = sp.SparseTensor(x.feats, x.coords)
    again.manager.build_plan(x.manager.plan, derive=True)
    with no_device_waits():
        counts = again.manager.batch_counts(down.coord_key, B)
    assert counts == tuple(want[:B])


def test_a_derived_layout_is_recorded_once_and_replayed(device):
    """A map reports the first derivation of each layout to its manager's plan, and ``derive``
    builds what the property would (the same orders and tables); an unknown name is refused."""
    x = sp.SparseTensor(*random_sparse(device, 3, seed=26))
    manager = x.manager
    kernel_map = manager.submanifold_map(x.coord_key, 3)
    entries = len(manager.plan)
    for _ in range(2):
        kernel_map.out_order, kernel_map.in_table
    derived = [name[:2] for name, _ in manager.plan[entries:]]
    assert derived == [("derive", "out_order"), ("derive", "partners")]
    assert all(name[2:] == ("sub", x.coord_key, 3) for name, _ in manager.plan[entries:])
    again = sp.SparseTensor(x.feats, x.coords)
    again.manager.build_plan(manager.plan, derive=True)
    replayed = again.manager.submanifold_map(again.coord_key, 3)
    assert replayed._out_order is not None and replayed._partner_table is not None
    assert torch.equal(replayed.out_order, kernel_map.out_order)
    assert torch.equal(replayed.in_table, kernel_map.in_table)
    with pytest.raises(ValueError, match="unknown derived layout"):
        replayed.derive("rows")


def test_kernel_maps_are_freed_with_their_manager():
    # no reference cycle between a manager's maps and their count group: the maps (and their
    # tables, on the device) go the moment the last tensor of the manager does, without waiting
    # for Python's cycle collector
    import gc
    import weakref
    x = sp.SparseTensor(*random_sparse("cpu", 3, seed=24))
    y = _PlanNet().double()(x)
    maps = [weakref.ref(m) for m in x.manager.kernel_maps().values()]
    assert maps and maps[0]().n_pairs > 0
    gc.disable()
    try:
        del x, y
        assert all(ref() is None for ref in maps)
    finally:
        gc.enable()


def test_pair_counts_read_back_for_all_maps_of_a_manager_at_once(device, no_device_waits):
    """The first map asked for its pair counts fills in those of every map its manager built, the
    same counts a direct count of each table gives; on CUDA, once counts are known, the pair list
    and a transposed map's output table are built without waiting for the device."""
    net = _PlanNet().double().to(device)
    x = sp.SparseTensor(*random_sparse(device, 3, seed=24))
    net(x)
    fresh = sp.SparseTensor(*random_sparse(device, 3, seed=25))
    fresh.manager.build_plan(x.manager.plan)  # the maps alone, their layouts not derived
    maps = list(fresh.manager.kernel_maps().values())
    group = maps[0].group  # the generative map (cached with its output set) among them
    assert len(group) == len(maps) + 1 and all(m.group is group for m in maps)
    maps = list(group)
    assert all(m._counts is None for m in maps)
    assert maps[-1].n_pairs == sum(maps[-1].counts)
    assert all(m._counts is not None for m in maps)
    for m in maps:
        if m.padded is None:
            assert m.counts == (m.n_in,)
            continue
        direct = [int((m.padded[:, k] < m.n_partner).sum()) for k in range(m.volume)]
        assert list(m.counts) == direct
        # (on CPU the pair list takes torch's nonzero: there is no wait to save)
        with no_device_waits() if device.type == "cuda" else contextlib.nullcontext():
            in_idx, out_idx, counts = m.pairs
            table = m.out_table
        expect = list(direct)
        if m.identity is not None:
            expect[m.identity] = 0
        assert list(counts) == expect and in_idx.shape[0] == out_idx.shape[0] == sum(expect)
        # every listed pair is a pair of its offset in the table
        k = torch.repeat_interleave(torch.arange(m.volume, device=device),
                                    torch.tensor(counts, device=device))
        centre, partner = (out_idx, in_idx) if m.centre_is_out else (in_idx, out_idx)
        assert torch.equal(m.padded[centre, k].long(), partner)
        assert int((table < m.n_in).sum()) == m.n_pairs
    # a map of no manager reads its own counts; a table without pairs gives empty pair lists
    from kernels.sparse.kmap import KernelMap
    alone = KernelMap(torch.tensor([[0, 2], [2, 2]], dtype=torch.int32, device=device), True, None,
                      2, 2, device)
    assert alone.group is None and alone.counts == (1, 0) and alone.n_pairs == 1
    empty = KernelMap(torch.full((3, 2), 2, dtype=torch.int32, device=device), True, None, 2, 3, device)
    assert empty.counts == (0, 0) and [p.numel() for p in empty.pairs[:2]] == [0, 0]


def test_state_dict_round_trip(device):
    torch.manual_seed(0)

    def net():
        return torch.nn.Sequential(sp.Conv3d(3, 8, 3, stride=2, bias=True), sp.BatchNorm(8),
                                   sp.ReLU(), sp.ConvTranspose3d(8, 4, 3, 2, generative=True),
                                   sp.Conv3d(4, 2, 1, bias=True)).double()
    a = net().to(device)
    feats, coords = random_sparse(device, 3, seed=14)
    a.train()
    a(sp.SparseTensor(feats, coords))  # update BN running stats
    a.eval()
    buf = io.BytesIO()
    torch.save(a.state_dict(), buf)
    buf.seek(0)
    b = net().to(device)
    b.load_state_dict(torch.load(buf, map_location=device))
    b.eval()
    assert set(a.state_dict()) >= {"0.kernel", "0.bias", "1.bn.running_mean", "3.kernel"}
    assert a[0].kernel.shape == (27, 3, 8) and a[0].weight is a[0].kernel
    x = sp.SparseTensor(feats, coords)
    torch.testing.assert_close(a(x).feats, b(x).feats, rtol=1e-12, atol=1e-12)  # CUDA atomics


@pytest.mark.parametrize("transposed", [False, True])
def test_kernel_layout_round_trip(device, transposed):
    dense = torch.randn(4, 3, 3, 3, 3, dtype=torch.float64, device=device)  # [Cout|Cin, ...]
    kernel = sp.kernel_from_dense(dense, transposed)
    assert kernel.shape == ((27, 3, 4) if not transposed else (27, 4, 3))
    torch.testing.assert_close(sp.kernel_to_dense(kernel, 3, transposed), dense, rtol=0, atol=0)
    # tap (dx, dy, dz) of the sparse kernel is dense[..., dx + 1, dy + 1, dz + 1]
    for j, (dx, dy, dz) in enumerate(sp.kernel_offsets(3, 3, 1, "cpu").tolist()):
        tap = dense[:, :, dx + 1, dy + 1, dz + 1]
        torch.testing.assert_close(kernel[j], tap if transposed else tap.t(), rtol=0, atol=0)


def test_tensor_attributes_and_to(device):
    feats, coords = random_sparse(device, 3, 2, seed=17)
    x = sp.SparseTensor(feats, coords, 2)
    assert x.batch_size == B and x.dimension == 3 and x.device.type == device.type
    assert x.dtype == torch.float64 and len(x) == len(coords) and "stride=2" in repr(x)
    assert x.to(device) is x
    y = x.to("cpu")
    assert y.device.type == "cpu" and torch.equal(y.coords, coords.cpu()) and y.stride == 2
    torch.testing.assert_close(y.feats, feats.cpu())
    if device.type == "cpu":
        assert y is x
    else:
        assert y.manager is not x.manager


def test_kaiming_fan_out_init():
    torch.manual_seed(0)
    conv = sp.Conv3d(64, 128, 3)
    std = (2.0 / (27 * 128)) ** 0.5
    assert abs(conv.kernel.std().item() / std - 1) < 0.02


def test_batchnorm_relu_match_torch(device):
    feats, coords = random_sparse(device, 4, seed=15)
    x = sp.SparseTensor(feats, coords)
    bn = sp.BatchNorm(4).double().to(device)
    ref = torch.nn.BatchNorm1d(4).double().to(device)
    torch.testing.assert_close(sp.ReLU()(bn(x)).feats, torch.relu(ref(feats)))


@pytest.mark.parametrize("dtype", [torch.float16, torch.bfloat16])
def test_low_precision_and_autocast(device, path, dtype):
    feats, coords = random_sparse(device, 16, seed=16, dtype=torch.float32)
    x = sp.SparseTensor(feats, coords)
    conv = sp.Conv3d(16, 8, 3, stride=2).to(device)
    with torch.no_grad():
        ref = conv(x).feats
        low = conv(x.replace(feats.to(dtype)))
    assert low.feats.dtype == dtype
    with torch.autocast(device.type, dtype=dtype):
        auto = conv(x)
        with torch.no_grad():  # no autograd Function on this path: autocast is turned off directly
            auto_inference = conv(x)
    assert auto.feats.dtype == dtype and auto_inference.feats.dtype == dtype
    # a few eps of the dtype (bf16 7.8e-3, fp16 9.8e-4): the scatter adds up to 27 terms in it
    tol = 2e-2 if dtype == torch.bfloat16 else 5e-3
    scale = ref.abs().max()
    for out in (low, auto, auto_inference):
        assert (out.feats.float() - ref).abs().max() <= tol * scale
    auto.feats.float().sum().backward()
    assert conv.kernel.grad.dtype == torch.float32 and torch.isfinite(conv.kernel.grad).all()


# ------------------------------------------------------------------ adversarial inputs

@torch.no_grad()
def test_empty_single_and_huge_coordinates(device, path):
    conv = sp.Conv3d(2, 3, 3, stride=2).double().to(device)
    empty = sp.SparseTensor(torch.zeros(0, 2, dtype=torch.float64, device=device),
                            torch.zeros(0, 4, dtype=torch.int32, device=device))
    out = conv(empty)
    assert out.feats.shape == (0, 3) and out.batch_size == 0
    assert sp.ConvTranspose3d(3, 2, 3, 2, generative=True).double().to(device)(out).feats.shape == (0, 2)
    assert sp.max_pool(empty, 2, 2).feats.shape == (0, 2)
    one = torch.tensor([[0, 65534, -65536, 7]], dtype=torch.int32, device=device)
    f = torch.randn(1, 2, dtype=torch.float64, device=device)
    y = conv(sp.SparseTensor(f, one))
    assert y.coords.tolist() == [[0, 65534, -65536, 6]]
    tap = sp.kernel_offsets(3, 3, 1, "cpu").tolist().index([0, 0, 1])  # 7 = 6 + 1
    torch.testing.assert_close(y.feats, f @ conv.kernel[tap])
    # offsets that leave the key range find nothing (no wrap-around into a neighbour field)
    edge = torch.tensor([[0, 65535, 0, 0], [0, -65536, 1, 0]], dtype=torch.int32, device=device)
    sub = sp.Conv3d(2, 3, 3).double().to(device)
    z = sub(sp.SparseTensor(f.repeat(2, 1), edge))
    centre = sp.kernel_offsets(3, 3, 1, "cpu").tolist().index([0, 0, 0])
    torch.testing.assert_close(z.feats, f.repeat(2, 1) @ sub.kernel[centre])


def test_bad_inputs(device):
    f = torch.randn(2, 3, device=device)
    c = torch.tensor([[0, 1, 2, 3], [0, 1, 2, 3]], dtype=torch.int32, device=device)
    with pytest.raises(ValueError, match="duplicate"):
        sp.SparseTensor(f, c)
    with pytest.raises(TypeError, match="coords"):
        sp.SparseTensor(f, c.long())
    with pytest.raises(ValueError, match="multiples"):
        sp.SparseTensor(f, torch.tensor([[0, 1, 2, 3], [0, 2, 2, 2]], dtype=torch.int32,
                                        device=device), stride=2)
    with pytest.raises(ValueError, match="spatial"):
        sp.SparseTensor(f[:1], torch.tensor([[0, 70000, 0, 0]], dtype=torch.int32, device=device))
    with pytest.raises(ValueError, match="batch"):
        sp.SparseTensor(f[:1], torch.tensor([[-1, 0, 0, 0]], dtype=torch.int32, device=device))
    with pytest.raises(ValueError, match="rows"):
        sp.SparseTensor(f[:1], c)
    x = sp.SparseTensor(f[:1], c[:1])
    with pytest.raises(ValueError, match="weight"):
        sp.Conv3d(4, 2, 3).to(device)(x)


@pytest.mark.parametrize("kernel_size,stride", [(1, 2), (2, 2), (3, 2), (3, 3), (5, 2), (4, 4)])
@pytest.mark.parametrize("tensor_stride", [1, 2])
@pytest.mark.parametrize("dim", [3, 2])
def test_strided_map_from_inputs_equals_lookup_per_output(device, kernel_size, stride, tensor_stride,
                                                         dim):
    # the CPU builder (from the input side, via each input's parent) gives the very table of the
    # per-output look-up of every offset (the CUDA builder), on negative coordinates too
    _, coords = random_sparse(device, 1, tensor_stride, dim, occupancy=0.4, seed=17, grid=8)
    coords[:, 1:] -= 4 * tensor_stride
    step = stride * tensor_stride
    down, parent = sp.kmap.downsample_coords(coords, step)
    assert torch.equal(sp.kmap.downsample_coords(coords, step, with_parent=False)[0], down)
    assert torch.equal(down.index_select(0, parent)[:, 1:],
                       torch.div(coords[:, 1:], step, rounding_mode="floor") * step)
    ref = sp.kmap.strided_map(sp.hashing.HashTable(coords), coords.shape[0], down, kernel_size,
                              tensor_stride)
    got = sp.kmap.strided_map_from_inputs(coords, parent, down, lambda: sp.hashing.HashTable(down),
                                          kernel_size, tensor_stride, step)
    assert torch.equal(got.padded, ref.padded)
    assert (got.n_in, got.n_out, got.centre_is_out) == (ref.n_in, ref.n_out, ref.centre_is_out)


@pytest.mark.parametrize("step", [1, 2, 3, 6, 8])
def test_downsample_coords_floors_negative_coordinates(device, step):
    # floor(c / step) * step on the spatial columns, unique and sorted, with each row's parent
    gen = torch.Generator().manual_seed(step)
    coords = torch.cat([torch.randint(0, 2, (300, 1), generator=gen),
                        torch.randint(-20, 20, (300, 3), generator=gen)], 1).to(torch.int32)
    coords = torch.unique(coords, dim=0)
    floored = coords.clone()
    floored[:, 1:] = torch.div(coords[:, 1:], step, rounding_mode="floor") * step
    ref, ref_parent = torch.unique(floored, dim=0, return_inverse=True)
    down, parent = sp.kmap.downsample_coords(coords.to(device), step)
    assert torch.equal(down.cpu(), ref) and torch.equal(parent.cpu(), ref_parent)
    edge = torch.tensor([[0, sp.hashing.COORD_MIN, 0, 0]], dtype=torch.int32, device=device)
    if step & (step - 1):  # flooring the lowest coordinate by a non-power of two leaves the range
        with pytest.raises(ValueError, match=f"floored to multiples of {step}"):
            sp.kmap.downsample_coords(edge, step)
    else:
        assert torch.equal(sp.kmap.downsample_coords(edge, step)[0], edge)


@pytest.mark.parametrize("dim", [3, 2])
def test_hash_lookup_matches_a_dict(device, dim):
    # [M, K]: row m, column k holds the row of centres[m] + offsets[k], the miss value where absent
    _, coords = random_sparse(device, 1, 1, dim, occupancy=0.4, seed=21)
    rows = {tuple(c): i for i, c in enumerate(coords.tolist())}
    offsets = sp.kernel_offsets(3, dim, 1, device)
    centres = coords[:7]
    for miss, count_duplicates in ((-1, True), (len(coords), False)):
        table = sp.hashing.HashTable(coords, count_duplicates=count_duplicates)
        assert (table.duplicates is None) != count_duplicates
        got = table.lookup(centres, offsets, miss=miss)
        ref = [[rows.get((c[0], *(a + b for a, b in zip(c[1:], o))), miss) for o in offsets.tolist()]
               for c in centres.tolist()]
        assert got.dtype == torch.int32 and got.tolist() == ref


@pytest.mark.parametrize("kernel_size", [3, 5])
@pytest.mark.parametrize("dim", [3, 2])
def test_submanifold_map_half_lookup_equals_full(device, kernel_size, dim):
    # the CPU builder looks up half the offsets and mirrors them; the table equals the look-up
    # of every offset (the CUDA builder)
    _, coords = random_sparse(device, 1, 2, dim, occupancy=0.5, seed=18, grid=7)
    coords[:, 1:] -= 6
    table = sp.hashing.HashTable(coords)
    got = sp.kmap.submanifold_map(coords, table, kernel_size, 2)
    ref = table.lookup(coords, sp.kernel_offsets(kernel_size, dim, 2, device), miss=len(coords))
    assert torch.equal(got.padded, ref)


def test_coordinate_bounds_of_derived_sets(device, monkeypatch):
    # every set derived from a checked input carries host bounds that hold its coordinates, so a
    # generative conv inside the key range reads nothing back; near the range's edge it still checks
    feats, coords = random_sparse(device, 2, 1, 3, occupancy=0.3, seed=5, grid=12)
    coords[:, 1:] -= 6
    x = sp.SparseTensor(feats, coords)
    down = sp.Conv3d(2, 2, 3, stride=4).double().to(device)(x)
    up = sp.ConvTranspose3d(2, 2, 3, stride=2, generative=True).double().to(device)

    def no_read_back(*args, **kwargs):
        raise AssertionError("read the coordinate range back")

    with monkeypatch.context() as m:
        m.setattr(sp.kmap, "check_coordinate_range", no_read_back)
        fine = up(down)
    half = sp.Conv3d(2, 2, 3, stride=2).double().to(device)(x)
    assert fine.stride == half.stride == 2
    (half + fine).to_bev()  # a union, then its BEV columns
    manager = x.manager
    for key in range(len(manager._sets)):
        s = manager._sets[key]
        assert s.bounds is not None
        if s.coords.shape[0]:
            assert s.bounds[0] <= int(s.coords[:, 1:].min()) and int(s.coords[:, 1:].max()) <= s.bounds[1]
    edge = torch.tensor([[0, sp.hashing.COORD_MAX - 1, 0, 0]], dtype=torch.int32, device=device)
    with pytest.raises(ValueError, match="spatial coordinates must lie"):
        up(sp.SparseTensor(feats[:1], edge, stride=2))


def test_from_unique_trusts_voxelized_rows_and_checks_bounds_on_the_host(device):
    # voxelize's own bounds make a tensor equal to the checked constructor's, with no read-back;
    # bounds outside the key range raise as the constructor does
    gen = torch.Generator().manual_seed(3)
    pts = (torch.rand(500, 3, generator=gen) * 4 - 2).to(device)
    from kernels import voxelize
    coords, feats, _, (lo, hi) = voxelize(pts, 0.1, return_bounds=True)
    assert lo == coords.amin(0).tolist() and hi == coords.amax(0).tolist()
    conv = sp.Conv3d(3, 4, 3).double().to(device)
    a = conv(sp.SparseTensor(feats.double(), coords))
    b = conv(sp.SparseTensor.from_unique(feats.double(), coords, lo, hi))
    assert torch.equal(a.coords, b.coords)
    torch.testing.assert_close(a.feats, b.feats)
    assert b.manager._sets[0].bounds == (min(lo[1:]), max(hi[1:]))
    with pytest.raises(ValueError, match="spatial coordinates must lie"):
        sp.SparseTensor.from_unique(feats, coords, lo, [hi[0], 70000, hi[2], hi[3]])
    with pytest.raises(ValueError, match="batch"):
        sp.SparseTensor.from_unique(feats, coords, [-1] + lo[1:], hi)
    assert voxelize(pts[:0], 0.1, return_bounds=True)[3] == ([0] * 4, [0] * 4)


@pytest.mark.parametrize("dtype,channels", [(torch.float32, 5), (torch.float32, 4), (torch.float16, 6),
                                            (torch.float16, 8), (torch.bfloat16, 4),
                                            (torch.float16, 3), (torch.float64, 2)])
def test_gather_rows_kernel_equals_index_select(device, monkeypatch, dtype, channels):
    # the Warp row gather (forced here on every device) copies the very bits of index_select on
    # src with a fill row appended, for zero and -inf fills and into a given buffer, in 64-bit
    # words (fp32 x4, fp16 x8, bf16 x4) or 32-bit ones (fp32 x5, fp16 x6); rows that are not whole
    # 32-bit words (odd fp16, fp64) take the torch way
    from kernels.sparse import rows
    gen = torch.Generator().manual_seed(channels)
    src = torch.randn(40, channels, generator=gen).to(device, dtype)
    index = torch.randint(0, 41, (300,), generator=gen, dtype=torch.int32).to(device)
    in_place = dtype != torch.float64 and channels * src.element_size() % 4 == 0
    for fill in (0.0, -torch.inf):
        source = rows.source(src, fill, warp=True)
        assert (source is src) == in_place
        ref = torch.cat([src, torch.full((1, channels), fill, dtype=dtype, device=device)])[index.long()]
        assert torch.equal(rows.gather_rows(source, 40, index, fill), ref)
        out = torch.empty(300, channels, dtype=dtype, device=device)
        assert rows.gather_rows(source, 40, index, fill, out=out) is out and torch.equal(out, ref)
    # rows of no channels take the torch way (there are no words to copy)
    empty = torch.zeros(40, 0, dtype=dtype, device=device)
    assert rows.source(empty, warp=True) is not empty
    assert rows.gather_rows(rows.source(empty, warp=True), 40, index).shape == (300, 0)
    # a gather of more threads than one launch takes runs as several launches of whole rows
    monkeypatch.setattr(rows, "_MAX_LAUNCH_THREADS", 7 * max(1, channels // 2))
    assert torch.equal(rows.gather_rows(rows.source(src, warp=True), 40, index),
                       torch.cat([src, src.new_zeros(1, channels)])[index.long()])


def test_gather_rows_kernel_on_unaligned_rows(device):
    # a source whose data is 32- but not 64-bit aligned is copied in 32-bit words, one only 16-bit
    # aligned takes the torch way; both give index_select's rows
    from kernels.sparse import rows
    gen = torch.Generator().manual_seed(1)
    base = torch.randn(41 * 8, generator=gen).to(device, torch.float16)
    index = torch.randint(0, 41, (200,), generator=gen, dtype=torch.int32).to(device)
    for start, in_place in ((2, True), (1, False)):
        src = base[start:start + 40 * 8].view(40, 8)
        source = rows.source(src, warp=True)
        assert (source is src) == in_place
        ref = torch.cat([src, src.new_zeros(1, 8)])[index.long()]
        assert torch.equal(rows.gather_rows(source, 40, index), ref)


@pytest.mark.parametrize("dtype,channels", [(torch.int32, 4), (torch.float16, 3), (torch.int64, 4)])
def test_select_rows_equals_index_select(device, monkeypatch, dtype, channels):
    # coordinate rows (int32 x4: 16 bytes) take the Warp row gather on CUDA; rows it cannot copy
    # (odd fp16, 64-bit values) and CPU rows take index_select; every way gives its rows, an
    # empty index none
    from kernels.sparse import rows
    gen = torch.Generator().manual_seed(channels)
    src = torch.randint(-1000, 1000, (50, channels), generator=gen).to(device, dtype)
    index = torch.randint(0, 50, (400,), generator=gen).to(device)
    kernel_calls = []
    gather_rows = rows.gather_rows
    monkeypatch.setattr(rows, "gather_rows", lambda *a, **k: kernel_calls.append(1) or gather_rows(*a, **k))
    assert torch.equal(rows.select_rows(src, index), src.index_select(0, index))
    assert rows.select_rows(src, index[:0]).shape == (0, channels)
    assert bool(kernel_calls) == (device.type == "cuda" and dtype == torch.int32)


@pytest.mark.parametrize("layout", ["padded", "gather"])
def test_convs_equal_with_and_without_the_row_gather_kernel(device, monkeypatch, request, layout):
    # a strided conv, a submanifold conv and a max pool through the padded / gather layouts give
    # the same outputs, and the convs the same gradients, whether their gathers run the Warp
    # kernel or index_select. The gradients' scatters (index_add_) sum in a different order on
    # each CUDA run unless torch is told to use its deterministic algorithms (two index_select
    # runs differ by ~1e-6 on an H100), so both runs use them.
    monkeypatch.setitem(spf.PADDED_MAX_ELEMENTS, device.type, (1 << 30, 1 << 30))
    monkeypatch.setitem(spf.GATHER_MIN_FILL, device.type, (0.0,) * 3 if layout == "gather" else (None,) * 3)
    deterministic = torch.are_deterministic_algorithms_enabled(), torch.is_deterministic_algorithms_warn_only_enabled()
    torch.use_deterministic_algorithms(True, warn_only=True)
    request.addfinalizer(lambda: torch.use_deterministic_algorithms(deterministic[0], warn_only=deterministic[1]))
    feats, coords = random_sparse(device, 4, dtype=torch.float32, seed=9)
    down, sub = sp.Conv3d(4, 6, 3, stride=2).to(device), sp.Conv3d(6, 6, 3).to(device)
    params = [*down.parameters(), *sub.parameters()]
    outs = []
    for warp_layouts in ((), ("padded", "gather")):
        monkeypatch.setitem(spf.WARP_GATHER_LAYOUTS, device.type, warp_layouts)
        f = feats.clone().requires_grad_(True)
        y = sub(down(sp.SparseTensor(f, coords)))
        (y.feats * torch.arange(1.0, 7.0, device=device)).sum().backward()
        with torch.no_grad():
            pooled = sp.max_pool(y, 2, 2).feats
        outs.append([y.feats.detach(), pooled, f.grad] + [p.grad for p in params])
        for p in params:
            p.grad = None
    assert outs[0][2].abs().sum() > 0
    for a, b in zip(*outs):
        assert torch.equal(a, b)


def test_odd_16bit_channels_take_the_row_gather_kernel_through_a_zero_channel(device, monkeypatch):
    # the 3-channel fp16 stem's 6-byte rows are not whole 32-bit words: with the Warp row gather
    # asked for, the gather layout appends a zero channel (to feats and the kernel) and the kernel
    # gathers them; output and weight gradient match index_select's 3-channel way. The GEMMs'
    # inner dimensions differ (27 x 4 against 27 x 3), so their fp16 roundings may; the bound is a
    # few fp16 ulps of the outputs' size
    from kernels.sparse import rows
    monkeypatch.setitem(spf.GATHER_MIN_FILL, device.type, (0.0,) * 3)
    monkeypatch.setitem(spf.MMA_GATHER, device.type, False)
    feats, coords = random_sparse(device, 3, dtype=torch.float16, seed=11)
    stem = sp.Conv3d(3, 8, 3, stride=2).to(device=device, dtype=torch.float16)
    kernel_gathers = []
    gather_rows = rows.gather_rows

    def counted(src_source, n_src, index, fill=0.0, out=None):
        kernel_gathers.append(src_source.shape[0] == n_src)
        return gather_rows(src_source, n_src, index, fill, out)
    monkeypatch.setattr(rows, "gather_rows", counted)
    outs = []
    for warp_layouts in ((), ("gather",)):
        monkeypatch.setitem(spf.WARP_GATHER_LAYOUTS, device.type, warp_layouts)
        kernel_gathers.clear()
        y = stem(sp.SparseTensor(feats, coords))
        (y.feats.float() * torch.arange(1.0, 9.0, device=device)).sum().backward()
        assert set(kernel_gathers) == {bool(warp_layouts)}  # every gather one way or the other
        outs.append((y.feats.detach().float(), stem.kernel.grad.float()))
        stem.kernel.grad = None
    (y0, g0), (y1, g1) = outs
    assert stem.kernel.shape == (27, 3, 8) and g1.shape == g0.shape
    assert g0.abs().sum() > 0
    torch.testing.assert_close(y1, y0, rtol=0, atol=4e-3 * y0.abs().max().item())
    torch.testing.assert_close(g1, g0, rtol=0, atol=4e-3 * g0.abs().max().item())


def test_max_pool_gradient_with_the_row_gather_kernel(device, monkeypatch):
    # a padded max pool in training gathers outside any conv's autograd Function: with the Warp
    # row gather switched on, its gradient still reaches the input (the kernel has no adjoint, so
    # such a gather takes index_select) and equals the one without the kernel
    monkeypatch.setitem(spf.PADDED_MAX_ELEMENTS, device.type, (1 << 30, 1 << 30))
    feats, coords = random_sparse(device, 4, dtype=torch.float32, seed=10)
    x = sp.SparseTensor(feats, coords)
    grads = []
    for warp_layouts in ((), ("padded",)):
        monkeypatch.setitem(spf.WARP_GATHER_LAYOUTS, device.type, warp_layouts)
        f = feats.clone().requires_grad_(True)
        y = sp.max_pool(x.replace(f), 2, 2)
        (y.feats * torch.arange(1.0, 5.0, device=device)).sum().backward()
        grads.append(f.grad)
    assert grads[0].abs().sum() > 0 and torch.equal(grads[0], grads[1])


def test_gather_fill_weighs_the_channels_each_layout_moves(monkeypatch):
    # the gather layout's fill is the map's fill for equal channel counts and scales with
    # (C_in + C_out) / (2 C_in): a 3 -> 64 conv takes the gather layout at a fill where a
    # 64 -> 64 one keeps the pair path
    feats, coords = random_sparse("cpu", 4, dtype=torch.float32, seed=5)
    x = sp.SparseTensor(feats, coords)
    kernel_map = x.manager.submanifold_map(x.coord_key, 3)
    fill = kernel_map.n_pairs / (kernel_map.volume * kernel_map.n_out)
    assert spf.gather_fill(kernel_map, 64, 64) == pytest.approx(fill)
    assert spf.gather_fill(kernel_map, 3, 64) == pytest.approx(fill * 67 / 6)
    monkeypatch.setitem(spf.GATHER_MIN_FILL, "cpu", (None, None, fill * 2))
    monkeypatch.setitem(spf.PADDED_MAX_ELEMENTS, "cpu", (0, 0))
    assert spf._layout(kernel_map, 64, 64, torch.float32, False) == "pairs"
    assert spf._layout(kernel_map, 3, 64, torch.float32, False) == "gather"


def test_gather_layout_fill_follows_the_training_dtype(monkeypatch):
    # GATHER_MIN_FILL holds one training threshold for fp32 and one for 16-bit feats (whose GEMMs
    # run on tensor cores on CUDA), and one for inference: a map between them takes the gather
    # layout only in 16-bit training
    feats, coords = random_sparse("cpu", 4, dtype=torch.float32, seed=5)
    x = sp.SparseTensor(feats, coords)
    kernel_map = x.manager.submanifold_map(x.coord_key, 3)
    fill = kernel_map.n_pairs / (kernel_map.volume * kernel_map.n_out)
    monkeypatch.setitem(spf.GATHER_MIN_FILL, "cpu", (fill + 0.01, fill - 0.01, fill + 0.01))
    monkeypatch.setitem(spf.PADDED_MAX_ELEMENTS, "cpu", (0, 0))
    chosen = {(dtype, grad): spf._layout(kernel_map, 4, 4, dtype, grad)
              for dtype in (torch.float32, torch.float16, torch.bfloat16) for grad in (True, False)}
    assert chosen == {(torch.float32, True): "pairs", (torch.float16, True): "gather",
                      (torch.bfloat16, True): "gather", (torch.float32, False): "pairs",
                      (torch.float16, False): "pairs", (torch.bfloat16, False): "pairs"}

"""The tensor-core kernels of kernels.sparse.mma_conv against torch: the gathered GEMM, the
weight gradient through a table, and the gather layout's convs with and without them."""
import pytest
import torch

import kernels.sparse as sp
import kernels.sparse.functional as spf
from kernels.sparse import kmap, mma_conv

needs_cuda = pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device")
# a 16-bit output rounds once (fp32 sums inside): bf16 keeps 8 bits of mantissa, fp16 11
ROUNDING = {torch.float16: 1e-3, torch.bfloat16: 8e-3}


def _table(m_rows: int, volume: int, n_src: int, gen: torch.Generator) -> torch.Tensor:
    """int32 [m_rows, volume] of partners in [0, n_src), 40 % misses (n_src or -1)."""
    table = torch.randint(0, n_src, (m_rows, volume), generator=gen, dtype=torch.int32)
    miss = torch.rand(m_rows, volume, generator=gen) < 0.4
    table[miss] = torch.where(torch.rand(int(miss.sum()), generator=gen) < 0.5, n_src, -1).int()
    return table


def _gathered(src: torch.Tensor, table: torch.Tensor) -> torch.Tensor:
    """float32 [M, K, C]: src's rows through table, zero rows for misses."""
    valid = (table >= 0) & (table < src.shape[0])
    rows = src.float()[table.clamp(0, src.shape[0] - 1).long()]
    return rows * valid.unsqueeze(-1)


def _assert_close(got: torch.Tensor, want: torch.Tensor, rtol: float) -> None:
    torch.testing.assert_close(got.float().cpu(), want, rtol=rtol, atol=rtol * want.abs().max().item())


def _order(table: torch.Tensor, grouped: bool, gen: torch.Generator) -> torch.Tensor:
    """int32 [M]: the table's rows in their order, or (``grouped``) shuffled with the first 300
    first, their partners at the odd offsets dropped: the kernels' first blocks of rows then skip
    those offsets."""
    if not grouped:
        return torch.arange(table.shape[0], dtype=torch.int32)
    table[:300, 1::2] = -1
    rest = 300 + torch.randperm(table.shape[0] - 300, generator=gen)
    return torch.cat([torch.randperm(300, generator=gen), rest]).int()


@pytest.mark.gpu
@needs_cuda
@pytest.mark.parametrize("dtype", [torch.float16, torch.bfloat16])
@pytest.mark.parametrize("c_src,c_dst,grouped,mirror", [(64, 64, False, False), (128, 64, True, False),
                                                        (64, 128, True, True)])
@pytest.mark.parametrize("min_blocks_per_sm", [0, 2])  # 1000 rows x 128 channels: tiles of 128, 64
def test_gather_gemm_matches_a_gathered_mm(dtype, c_src, c_dst, grouped, mirror, min_blocks_per_sm,
                                           monkeypatch):
    monkeypatch.setattr(mma_conv, "MIN_BLOCKS_PER_SM", min_blocks_per_sm)
    gen = torch.Generator().manual_seed(0)
    n_src, m_rows, volume = 3000, 1000, 27  # 1000 rows: 7 whole blocks of 128 and a partial one
    src = torch.randn(n_src, c_src, generator=gen).to(dtype)
    table = _table(m_rows, volume, n_src, gen)
    order = _order(table, grouped, gen)
    weight_t = (torch.randn(volume, c_dst, c_src, generator=gen) / 8).to(dtype)
    used = weight_t.flip(0) if mirror else weight_t  # offset k multiplies weight_t[K-1-k]
    want = torch.einsum("mkc,knc->mn", _gathered(src, table), used.float())
    got = mma_conv.gather_gemm(src.cuda(), table.cuda(), weight_t.cuda(), order.cuda(), mirror=mirror)
    assert got.dtype == dtype and got.shape == (m_rows, c_dst)
    _assert_close(got, want, ROUNDING[dtype])


@pytest.mark.gpu
@needs_cuda
@pytest.mark.parametrize("dtype", [torch.float16, torch.bfloat16])
def test_gather_gemm_adds_the_bias_and_applies_the_relu_before_rounding(dtype):
    gen = torch.Generator().manual_seed(2)
    n_src, m_rows, volume, c_src, c_dst = 2000, 700, 27, 64, 128
    src = torch.randn(n_src, c_src, generator=gen).to(dtype)
    table = _table(m_rows, volume, n_src, gen)
    order = _order(table, True, gen)
    weight_t = (torch.randn(volume, c_dst, c_src, generator=gen) / 8).to(dtype)
    bias = torch.randn(c_dst, generator=gen).to(dtype)
    sums = torch.einsum("mkc,knc->mn", _gathered(src, table), weight_t.float()) + bias.float()
    args = (src.cuda(), table.cuda(), weight_t.cuda(), order.cuda(), bias.cuda())
    _assert_close(mma_conv.gather_gemm(*args), sums, ROUNDING[dtype])
    relu = mma_conv.gather_gemm(*args, relu=True)
    assert bool((relu >= 0).all()) and 0.3 < float((relu == 0).float().mean()) < 0.7
    _assert_close(relu, sums.clamp(min=0), ROUNDING[dtype])
    with pytest.raises(ValueError, match="bias must hold 128 values"):
        mma_conv.gather_gemm(*args[:4], bias.cuda().float())


@pytest.mark.gpu
@needs_cuda
@pytest.mark.parametrize("kind", ["submanifold", "strided3", "strided2"])
def test_inference_convs_on_the_mma_kernels_match_the_padded_layout(kind, monkeypatch):
    """A 16-bit inference conv with bias and ReLU: the mma kernel (the gather layout, bias and
    ReLU in its epilogue) against the padded layout's gather + GEMM."""
    x, volume, _ = _conv_of(kind, _voxels("cuda", 64))
    kernel_size = 2 if kind == "strided2" else 3
    stride = 1 if kind == "submanifold" else 2
    gen = torch.Generator().manual_seed(3)
    weight = (torch.randn(volume, 64, 128, generator=gen) / 16).cuda()
    bias = torch.randn(128, generator=gen).cuda()
    calls = []
    monkeypatch.setattr(mma_conv, "gather_gemm", _counted(mma_conv.gather_gemm, calls))
    outputs = []
    for mma in (True, False):
        calls.clear()
        monkeypatch.setitem(spf.MMA_MIN_FILL, "cuda", (None, 0.0 if mma else None))
        with torch.no_grad(), torch.autocast("cuda", dtype=torch.float16):
            outputs.append(sp.conv(x, weight, kernel_size, stride, bias=bias, relu=True).feats)
        assert len(calls) == int(mma)
    fused, padded = outputs
    assert fused.dtype == torch.float16 and bool((fused >= 0).all())
    # each rounds its fp32 sums once, the padded layout's bias is added after that rounding
    _assert_close(fused, padded.float().cpu(), 2 * ROUNDING[torch.float16])


@pytest.mark.gpu
@needs_cuda
@pytest.mark.parametrize("gather_a,grouped,dtype,mirror", [(True, False, torch.float16, False),
                                                          (False, True, torch.float16, True),
                                                          (False, True, torch.bfloat16, False)])
@pytest.mark.parametrize("c_a,c_b", [(64, 64), (64, 128), (128, 64), (128, 128)])
@pytest.mark.parametrize("min_blocks_per_sm", [0, 2])  # chunks of 8192 rows (three), of fewer
def test_weight_grad_sums_the_products_of_every_row(gather_a, grouped, dtype, mirror, c_a, c_b,
                                                    min_blocks_per_sm, monkeypatch):
    monkeypatch.setattr(mma_conv, "MIN_BLOCKS_PER_SM", min_blocks_per_sm)
    gen = torch.Generator().manual_seed(1)
    m_rows, volume, n_other = 2 * mma_conv.GRAD_CHUNK_ROWS + 300, 8, 5000
    table = _table(m_rows, volume, n_other, gen)
    order = _order(table, grouped, gen)
    a = torch.randn(n_other if gather_a else m_rows, c_a, generator=gen).to(dtype)
    b = torch.randn(m_rows if gather_a else n_other, c_b, generator=gen).to(dtype)
    if gather_a:
        want = torch.einsum("mka,mb->kab", _gathered(a, table), b.float())
    else:
        want = torch.einsum("ma,mkb->kab", a.float(), _gathered(b, table))
    got = mma_conv.weight_grad(a.cuda(), b.cuda(), table.cuda(), order.cuda(), gather_a, mirror)
    if mirror:  # offset k's sum lands in grad[K-1-k]
        want = want.flip(0)
    assert got.dtype == torch.float32 and got.shape == (volume, c_a, c_b)
    _assert_close(got, want, 1e-5)  # the same fp32 products, summed in another order


def test_small_grids_take_smaller_blocks_to_keep_every_sm_busy(monkeypatch):
    monkeypatch.setattr(mma_conv, "_sm_count", lambda index: 132)  # an H100: 264 blocks wanted
    cuda = torch.device("cuda", 0)
    # gather_gemm (blocks of 128 rows): 128 output channels a block while the row blocks fill the grid
    assert mma_conv._gemm_cols(264, 128, cuda) == 128
    assert mma_conv._gemm_cols(263, 128, cuda) == 64
    assert mma_conv._gemm_cols(8, 64, cuda) == 64
    assert mma_conv._gemm_cols(132, 256, cuda) == 128  # 2 column tiles: 264 blocks
    # weight_grad: whole chunks of 8192 rows where they fill it, else fewer rows, at least 512
    assert mma_conv._grad_chunk_rows(650_000, 27, cuda) == mma_conv.GRAD_CHUNK_ROWS
    assert mma_conv._grad_chunk_rows(6260, 27, cuda) == 640        # 10 chunks x 27 offsets
    assert mma_conv._grad_chunk_rows(105_000, 1, cuda) == mma_conv.MIN_GRAD_CHUNK_ROWS  # a 1x1 conv
    assert mma_conv._grad_chunk_rows(100, 27, cuda) == mma_conv.MIN_GRAD_CHUNK_ROWS
    assert mma_conv._grad_chunk_rows(20_000, 27, cuda) == 2048      # 10 chunks
    monkeypatch.setattr(mma_conv, "MIN_BLOCKS_PER_SM", 0)  # the widest chunks, as before
    assert mma_conv._grad_chunk_rows(20_000, 27, cuda) == mma_conv.GRAD_CHUNK_ROWS


def test_stages_keep_the_deepest_ring_that_lets_two_blocks_share_an_sm():
    # a tile ring of up to MAX_STAGES steps in BLOCK_SHARED_BYTES; two blocks of that ring, their
    # static shared memory (at most 1.5 KiB) and the 1 KiB CUDA reserves a block fit an SM's 228 KiB
    assert 2 * (mma_conv.BLOCK_SHARED_BYTES + 1536 + 1024) <= 228 * 1024
    gemm_step = (mma_conv.GEMM_ROWS + 128) * (64 + 8) * 2     # 128 columns, 64 channels a step
    assert mma_conv._stages(gemm_step) == 3 and 3 * gemm_step <= mma_conv.BLOCK_SHARED_BYTES
    assert mma_conv._stages((mma_conv.GEMM_ROWS + 64) * (64 + 8) * 2) == 4
    assert mma_conv._stages((mma_conv.GEMM_ROWS + 128) * (32 + 8) * 2) == mma_conv.MAX_STAGES
    assert mma_conv._stages(mma_conv.BLOCK_SHARED_BYTES) == 2  # the pipeline's two, past the budget


def test_multiplied_rows_counts_a_block_of_rows_per_offset_one_of_them_has_a_partner():
    n_src = 50
    table = torch.full((300, 4), n_src, dtype=torch.int32)  # n_src and -1: misses
    table[:128, 0] = 7                           # block 0 (rows 0-127): offset 0
    table[128:, 1] = -1
    table[150, 2], table[200, 1] = 49, 3         # block 1 (rows 128-255): offsets 2 and 1
    table[299, 3] = 49                           # block 2 (rows 256-299): offset 3
    order = torch.arange(300, dtype=torch.int32)
    assert mma_conv.multiplied_rows(table, order, n_src) == (1 + 2 + 1) * mma_conv.GEMM_ROWS
    reversed_order = order.flip(0)               # blocks of rows 299-172 (offsets 3, 1), 171-44 (2, 0), 43-0 (0)
    assert mma_conv.multiplied_rows(table, reversed_order, n_src) == (2 + 2 + 1) * mma_conv.GEMM_ROWS


def _voxels(device, channels: int, seed: int = 0) -> sp.SparseTensor:
    """~1000 voxels of 2 batch items on a 12^3 grid at tensor stride 2."""
    gen = torch.Generator().manual_seed(seed)
    coords = (torch.rand(2, 12, 12, 12, generator=gen) < 0.3).nonzero().int()
    coords[:, 1:] *= 2
    feats = torch.randn(len(coords), channels, generator=gen)
    return sp.SparseTensor(feats.to(device), coords.to(device), 2)


def _conv_of(kind: str, x: sp.SparseTensor):
    """(input, kernel volume, fn(input, weight) -> SparseTensor) of one conv kind on x's voxels."""
    if kind == "transposed":  # from x's stride-4 downsampling back onto x's voxels
        return sp.max_pool(x, 2, 2), 27, lambda a, w: sp.conv_transpose(a, w, 3, 2, target=x)
    kernel_size, stride = {"submanifold": (3, 1), "strided3": (3, 2), "strided2": (2, 2)}[kind]
    return x, kernel_size ** 3, lambda a, w: sp.conv(a, w, kernel_size, stride=stride)


def _conv_grads(x: sp.SparseTensor, weight: torch.Tensor, fn, dtype: torch.dtype, mma: bool,
                monkeypatch):
    """Output and the gradients of a fixed linear loss of one 16-bit conv on the gather layout,
    its GEMMs on the mma kernels or not."""
    monkeypatch.setitem(spf.MMA_GATHER, x.device.type, mma)
    feats = x.feats.to(dtype).requires_grad_(True)
    w = weight.clone().requires_grad_(True)
    out = fn(x.replace(feats), w).feats
    probe = torch.linspace(-1, 1, out.numel(), device=out.device).view_as(out).to(dtype)
    (out * probe).sum().backward()
    return out.detach(), feats.grad, w.grad


@pytest.mark.gpu
@needs_cuda
@pytest.mark.parametrize("kind,dtype", [("submanifold", torch.float16), ("strided3", torch.float16),
                                        ("strided2", torch.float16), ("transposed", torch.float16),
                                        ("submanifold", torch.bfloat16)])
def test_gather_layout_on_the_mma_kernels_matches_torch_gemms(kind, dtype, monkeypatch):
    monkeypatch.setitem(spf.GATHER_MIN_FILL, "cuda", (0.0, 0.0, 0.0))
    monkeypatch.setitem(spf.PADDED_MIN_INPUT_FILL, "cuda", (None, None))
    x, volume, fn = _conv_of(kind, _voxels("cuda", 64))
    weight = torch.randn(volume, 64, 128, device="cuda") / 16
    calls = []
    monkeypatch.setattr(mma_conv, "gather_gemm", _counted(mma_conv.gather_gemm, calls))
    fused = _conv_grads(x, weight, fn, dtype, True, monkeypatch)
    assert len(calls) == 2, "the forward and the input gradient did not both run on the mma kernels"
    torch_gemms = _conv_grads(x, weight, fn, dtype, False, monkeypatch)
    for got, want in zip(fused, torch_gemms):
        # the torch path rounds each block's 16-bit weight-gradient product before its fp32 sum
        _assert_close(got, want.float().cpu(), 4 * ROUNDING[dtype])


def _counted(fn, calls: list):
    def wrapper(*args, **kwargs):
        calls.append(fn.__name__)
        return fn(*args, **kwargs)
    return wrapper


def test_mma_kernels_take_16_bit_rows_of_whole_64_channel_blocks_on_recent_gpus(monkeypatch):
    cuda = torch.device("cuda", 0)
    monkeypatch.setattr(mma_conv, "_arch", lambda index: 75)  # a T4: no m16n8k16 mma
    assert not mma_conv.supports(64, 128, torch.float16, cuda)
    monkeypatch.setattr(mma_conv, "_arch", lambda index: 90)
    assert mma_conv.supports(64, 128, torch.float16, cuda)
    assert mma_conv.supports(128, 64, torch.bfloat16, cuda)
    assert not mma_conv.supports(64, 64, torch.float32, cuda)
    assert not mma_conv.supports(96, 64, torch.float16, cuda)
    assert not mma_conv.supports(3, 64, torch.float16, cuda)
    assert not mma_conv.supports(64, 64, torch.float16, torch.device("cpu"))
    assert not spf.MMA_GATHER["cpu"]


def test_mma_kernels_reject_what_they_cannot_run():
    assert not mma_conv.takes(torch.zeros(5, 64).half())  # CPU rows
    table, order = torch.zeros(10, 27, dtype=torch.int32), torch.arange(10, dtype=torch.int32)
    with pytest.raises(ValueError, match="fp16 / bf16 CUDA rows"):
        mma_conv.gather_gemm(torch.zeros(5, 64).half(), table, torch.zeros(27, 64, 64).half(), order)
    with pytest.raises(ValueError, match="contiguous int32"):
        mma_conv.weight_grad(torch.zeros(5, 64).half(), torch.zeros(10, 64).half(),
                             table.long(), order, gather_a=True)
    with pytest.raises(ValueError, match=r"order must be a contiguous int32 \[10\]"):
        mma_conv.weight_grad(torch.zeros(5, 64).half(), torch.zeros(10, 64).half(),
                             table, order[:5], gather_a=True)


def test_mma_rule_takes_the_convs_the_kernels_run(monkeypatch):
    """The layout rule of :data:`functional.MMA_MIN_FILL`, with a GPU the kernels take faked onto
    the CPU's tables (whose other rules give the pair path): 16-bit convs of whole 64-channel
    blocks take the gather layout, in inference only those centred on their outputs."""
    monkeypatch.setitem(spf.MMA_GATHER, "cpu", True)
    monkeypatch.setitem(spf.MMA_MIN_FILL, "cpu", (0.0, 0.0))
    monkeypatch.setitem(spf.GATHER_MIN_FILL, "cpu", (None, None, None))
    monkeypatch.setattr(mma_conv, "supports",
                        lambda c_in, c_out, dtype, device: c_in % 64 == c_out % 64 == 0 and dtype.itemsize == 2)
    x = _voxels("cpu", 8)
    manager = x.manager
    conv_map = manager.submanifold_map(x.coord_key, 3)
    transposed_map = manager.transposed_map(sp.max_pool(x, 2, 2).coord_key, x.coord_key, 3)
    half = torch.float16
    for needs_grad in (False, True):
        assert spf._layout(conv_map, 64, 128, half, needs_grad) == "gather"
        assert spf._layout(conv_map, 3, 64, half, needs_grad) == "pairs"
        assert spf._layout(conv_map, 64, 64, torch.float32, needs_grad) == "pairs"
    assert spf._layout(transposed_map, 64, 64, half, needs_grad=True) == "gather"
    assert spf._layout(transposed_map, 64, 64, half, needs_grad=False) == "pairs"
    monkeypatch.setitem(spf.MMA_MIN_FILL, "cpu", (0.99, None))  # above this map's fill
    assert spf._layout(conv_map, 64, 128, half, needs_grad=True) == "pairs"
    assert spf._layout(conv_map, 64, 128, half, needs_grad=False) == "pairs"


def test_gather_layout_keeps_torch_gemms_on_cpu(monkeypatch):
    """On CPU the gather layout never asks for the mma kernels (they are CUDA-only)."""
    monkeypatch.setitem(spf.GATHER_MIN_FILL, "cpu", (0.0, 0.0, 0.0))
    monkeypatch.setattr(mma_conv, "gather_gemm", _counted(mma_conv.gather_gemm, calls := []))
    x = _voxels("cpu", 64)
    out = sp.conv(x, torch.randn(27, 64, 64), 3).feats
    assert out.shape == (x.feats.shape[0], 64) and not calls


def test_out_order_groups_the_outputs_by_their_offsets_with_a_partner():
    x = _voxels("cpu", 8)
    kernel_map = x.manager.submanifold_map(x.coord_key, 3)
    order = kernel_map.out_order
    assert order.dtype == torch.int32
    assert torch.equal(order.sort().values, torch.arange(kernel_map.n_out, dtype=torch.int32))
    masks = (kernel_map.out_table < kernel_map.n_in).long() @ (1 << torch.arange(27))
    sorted_masks = masks[order.long()]
    assert bool((sorted_masks[1:] >= sorted_masks[:-1]).all())
    assert len(torch.unique(masks)) > 1  # a real sort, not the identity on equal masks


def test_row_orders_sort_by_their_first_offsets_and_keep_ties_in_row_order():
    """The order's key is a mask of the first ``ORDER_KEY_OFFSETS`` offsets: rows that differ
    only at later offsets tie, and ties keep their row order (a stable sort)."""
    miss, last = 9, kmap.ORDER_KEY_OFFSETS - 1
    table = torch.full((5, kmap.ORDER_KEY_OFFSETS + 2), miss, dtype=torch.int32)
    table[0, 3] = table[1, last + 1] = table[2, 0] = table[3, last + 2] = table[4, 3] = 0
    table[[0, 4], last] = 0  # the last offset that counts: the highest bit of the key
    # keys: 2^last + 8, 0 (offset last+1 ignored), 1, 0 (offset last+2 ignored), 2^last + 8
    assert kmap._sorted_by_offsets(table, miss).tolist() == [1, 3, 2, 0, 4]


@pytest.mark.parametrize("kind", ["strided3", "transposed"])
def test_in_table_holds_each_inputs_partner_at_each_offset(kind):
    x = _voxels("cpu", 8)
    manager = x.manager
    if kind == "transposed":
        coarse = sp.max_pool(x, 2, 2)
        kernel_map = manager.transposed_map(coarse.coord_key, x.coord_key, 3)
    else:
        kernel_map = manager.strided_map(x.coord_key, manager.downsample(x.coord_key, 2), 3)
    in_table, out_table = kernel_map.in_table, kernel_map.out_table
    assert in_table.shape == (kernel_map.n_in, kernel_map.volume) and in_table.dtype == torch.int32
    pairs = {(int(o), int(k), int(i)) for (o, k), i in zip((out_table < kernel_map.n_in).nonzero(),
                                                           out_table[out_table < kernel_map.n_in])}
    seen = {(int(o), int(k), int(i)) for (i, k), o in zip((in_table < kernel_map.n_out).nonzero(),
                                                          in_table[in_table < kernel_map.n_out])}
    assert seen == pairs and len(pairs) == kernel_map.n_pairs > 0
    order = kernel_map.in_order
    assert torch.equal(order.sort().values, torch.arange(kernel_map.n_in, dtype=torch.int32))

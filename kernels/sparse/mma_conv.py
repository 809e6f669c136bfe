"""Gathered GEMMs on tensor cores: the gather layout's conv and weight gradient without gathered rows.

The gather layout (:mod:`kernels.sparse.functional`) multiplies a table's partner rows by the
kernel: ``out[m] = sum_k src[table[m, k]] @ W[k]`` (table int32 [M, K], a miss: an index outside
``[0, len(src))``). Done with torch, the partners are first gathered into a [rows, K*C] buffer
that the GEMM then reads: twice the bytes of that buffer through memory, around the GEMM. The two
CUDA kernels here read the partner rows straight into shared memory instead, and multiply them
there on the tensor cores (PTX ``mma.sync`` m16n8k16, fp16 or bf16 inputs, fp32 sums), written
as Warp kernels whose block body is a native CUDA snippet (``wp.func_native``, compiled by Warp's
NVRTC like any Warp kernel):

- :func:`gather_gemm`: ``out[m] = sum_k src[table[m, k]] @ weight_t[k].T``, a block of 128 rows x
  64 output channels per CUDA block (256 threads), the K offsets and C_src channels walked in
  steps of 32 channels, each step's partner rows and weights loaded into registers while the
  previous step's are multiplied (double-buffered shared memory);
- :func:`weight_grad`: ``grad[k] = sum_m a[m]^T b[m]`` where one of ``a`` / ``b`` is read through
  ``table[:, k]`` (the other at row m), a 64 x 64 block of ``grad[k]`` per CUDA block (128 threads)
  over one chunk of rows; the chunks' partial sums are added by torch (deterministic, no atomics).

CUDA only, channels multiples of 64 (:func:`supports`), rows 16-byte aligned.
"""
# (no ``from __future__ import annotations``: Warp evaluates the kernels' annotations, which name
# variables of the enclosing factory)
import functools

import torch
import warp as wp  # kernels are only defined here; runtime.launch initialises Warp on first use

from ..runtime import launch

CHANNEL_MULTIPLE = 64   # C_src, C_dst of every GEMM here are multiples of this
GEMM_ROWS, GEMM_COLS, GEMM_THREADS = 128, 64, 256  # gather_gemm's block: rows x output channels
GRAD_TILE, GRAD_THREADS = 64, 128                  # weight_grad's block: 64 x 64 of grad[k]
GRAD_CHUNK_ROWS = 8192  # rows one weight_grad block sums (its partial sums: M / this x K x C x C fp32)

_TYPES = {torch.float16: (wp.float16, "f16"), torch.bfloat16: (wp.bfloat16, "bf16")}

# The shared pieces of both snippets. Tiles in shared memory are stored [row][32 + 8 halves]
# (the 8 of padding put the fragment loads of a warp on 32 distinct banks). A warp multiplies a
# 32 x 32 part of its block's product: 2 x 4 mma tiles of 16 x 8, ``acc[i][j][0..3]`` holding
# rows (i * 16 + gid, + 8) and columns (j * 8 + 2 * tig, + 1) of it.
_MMA = """
#define TILE_LD 40
#define MMA_TILE(a_tile, b_tile, wm, wn, acc)                                                    \\
    _Pragma("unroll") for (int ks = 0; ks < 32; ks += 16) {                                      \\
        unsigned af[2][4], bf[4][2];                                                             \\
        _Pragma("unroll") for (int i = 0; i < 2; ++i) {                                          \\
            const unsigned short* p = a_tile + ((wm) + i * 16 + gid) * TILE_LD + ks + tig * 2;   \\
            af[i][0] = *(const unsigned*)(p);                                                    \\
            af[i][1] = *(const unsigned*)(p + 8 * TILE_LD);                                      \\
            af[i][2] = *(const unsigned*)(p + 8);                                                \\
            af[i][3] = *(const unsigned*)(p + 8 * TILE_LD + 8);                                  \\
        }                                                                                        \\
        _Pragma("unroll") for (int j = 0; j < 4; ++j) {                                          \\
            const unsigned short* q = b_tile + ((wn) + j * 8 + gid) * TILE_LD + ks + tig * 2;    \\
            bf[j][0] = *(const unsigned*)(q);                                                    \\
            bf[j][1] = *(const unsigned*)(q + 8);                                                \\
        }                                                                                        \\
        _Pragma("unroll") for (int i = 0; i < 2; ++i)                                            \\
        _Pragma("unroll") for (int j = 0; j < 4; ++j)                                            \\
            asm volatile("mma.sync.aligned.m16n8k16.row.col.f32.{t}.{t}.f32 "                    \\
                         "{%0,%1,%2,%3}, {%4,%5,%6,%7}, {%8,%9}, {%0,%1,%2,%3};"         \\
                         : "+f"(acc[i][j][0]), "+f"(acc[i][j][1]), "+f"(acc[i][j][2]),           \\
                           "+f"(acc[i][j][3])                                                    \\
                         : "r"(af[i][0]), "r"(af[i][1]), "r"(af[i][2]), "r"(af[i][3]),           \\
                           "r"(bf[j][0]), "r"(bf[j][1]));                                        \\
    }
const int lane = threadIdx.x & 31, warp_id = threadIdx.x >> 5;
const int gid = lane >> 2, tig = lane & 3;
float acc[2][4][4];
_Pragma("unroll") for (int i = 0; i < 2; ++i)
_Pragma("unroll") for (int j = 0; j < 4; ++j)
_Pragma("unroll") for (int e = 0; e < 4; ++e) acc[i][j][e] = 0.0f;
const uint4 zero4 = make_uint4(0u, 0u, 0u, 0u);
"""

# out[m] = sum_k src[table[m, k]] @ weight_t[k].T for the block (mb, nb): rows mb * 128 ..,
# output channels nb * 64 ..; thread t loads vector t % 4 (8 channels) of rows t / 4 and t / 4 + 64
# of each step's 32 channels, and of output channel t / 4's weights.
_GATHER_GEMM = _MMA + """
__shared__ __align__(16) unsigned short a_tiles[2][128 * TILE_LD];
__shared__ __align__(16) unsigned short b_tiles[2][64 * TILE_LD];
const int n_src = src.shape[0], c_src = src.shape[1];
const int m_rows = table.shape[0], volume = table.shape[1], c_dst = out.shape[1];
const int wm = (warp_id >> 1) * 32, wn = (warp_id & 1) * 32;
const int row = threadIdx.x >> 2, vec = threadIdx.x & 3;
const int m0 = mb * 128 + row, m1 = m0 + 64;
const int n_col = nb * 64 + row;
const int row_vecs = c_src >> 3, chunks = c_src >> 5, steps = volume * chunks;
const uint4* src_v = reinterpret_cast<const uint4*>(src.data);
const uint4* w_v = reinterpret_cast<const uint4*>(weight_t.data);
const int* tab = reinterpret_cast<const int*>(table.data);
uint4 r0 = zero4, r1 = zero4, rw = zero4;
for (int s = 0; s <= steps; ++s) {
    if (s < steps) {
        const int k = s / chunks, v = (s - k * chunks) * 4 + vec;
        const int i0 = m0 < m_rows ? tab[(size_t)m0 * volume + k] : -1;
        const int i1 = m1 < m_rows ? tab[(size_t)m1 * volume + k] : -1;
        r0 = (i0 >= 0 && i0 < n_src) ? src_v[(size_t)i0 * row_vecs + v] : zero4;
        r1 = (i1 >= 0 && i1 < n_src) ? src_v[(size_t)i1 * row_vecs + v] : zero4;
        rw = w_v[((size_t)k * c_dst + n_col) * row_vecs + v];
    }
    if (s > 0) {
        MMA_TILE(a_tiles[(s - 1) & 1], b_tiles[(s - 1) & 1], wm, wn, acc)
    }
    if (s < steps) {
        *reinterpret_cast<uint4*>(&a_tiles[s & 1][row * TILE_LD + vec * 8]) = r0;
        *reinterpret_cast<uint4*>(&a_tiles[s & 1][(row + 64) * TILE_LD + vec * 8]) = r1;
        *reinterpret_cast<uint4*>(&b_tiles[s & 1][row * TILE_LD + vec * 8]) = rw;
    }
    __syncthreads();
}
unsigned* out_u = reinterpret_cast<unsigned*>(out.data);
_Pragma("unroll") for (int i = 0; i < 2; ++i)
_Pragma("unroll") for (int j = 0; j < 4; ++j)
_Pragma("unroll") for (int h = 0; h < 2; ++h) {
    const int m = mb * 128 + wm + i * 16 + gid + h * 8;
    const int n = nb * 64 + wn + j * 8 + tig * 2;
    if (m < m_rows) {
        unsigned packed;
        asm("cvt.rn.{t}x2.f32 %0, %1, %2;" : "=r"(packed) : "f"(acc[i][j][2 * h + 1]), "f"(acc[i][j][2 * h]));
        out_u[((size_t)m * c_dst + n) >> 1] = packed;
    }
}
"""

# partial[chunk, k] (64 x 64 block tile of C_a x C_b) = sum over the chunk's rows m of
# a_row(m)^T b_row(m), one of them read through table[m, k]; per step 32 rows, thread t loads
# vector (t / 32, + 4) (8 channels) of row t % 32 of both operands and stores them transposed
# ([channel][row]), the layout the mma fragments read.
_WEIGHT_GRAD = _MMA + """
__shared__ __align__(16) unsigned short a_tiles[2][64 * TILE_LD];
__shared__ __align__(16) unsigned short b_tiles[2][64 * TILE_LD];
const int n_a = a.shape[0], c_a = a.shape[1], n_b = b.shape[0], c_b = b.shape[1];
const int m_rows = table.shape[0], volume = table.shape[1];
const int tiles_b = c_b >> 6, ta = tile / tiles_b, tb = tile - ta * tiles_b;
const int wm = (warp_id >> 1) * 32, wn = (warp_id & 1) * 32;
const int row = lane, vec = warp_id;  // this thread's row of a step, its vectors vec and vec + 4
const int a_vecs = c_a >> 3, b_vecs = c_b >> 3;
const uint4* a_v = reinterpret_cast<const uint4*>(a.data);
const uint4* b_v = reinterpret_cast<const uint4*>(b.data);
const int* tab = reinterpret_cast<const int*>(table.data);
const int first = chunk * chunk_rows;
const int last = min(m_rows, first + chunk_rows);
const int steps = last > first ? (last - first + 31) >> 5 : 0;
uint4 ra[2], rb[2];
for (int s = 0; s <= steps; ++s) {
    if (s < steps) {
        const int m = first + s * 32 + row;
        int ia = -1, ib = -1;
        if (m < last) {
            const int partner = tab[(size_t)m * volume + k];
            ia = gather_a ? partner : m;
            ib = gather_a ? m : partner;
        }
        _Pragma("unroll") for (int h = 0; h < 2; ++h) {
            const int v = vec + 4 * h;
            ra[h] = (ia >= 0 && ia < n_a) ? a_v[(size_t)ia * a_vecs + ta * 8 + v] : zero4;
            rb[h] = (ib >= 0 && ib < n_b) ? b_v[(size_t)ib * b_vecs + tb * 8 + v] : zero4;
        }
    }
    if (s > 0) {
        MMA_TILE(a_tiles[(s - 1) & 1], b_tiles[(s - 1) & 1], wm, wn, acc)
    }
    if (s < steps) {
        _Pragma("unroll") for (int h = 0; h < 2; ++h) {
            const unsigned short* ha = reinterpret_cast<const unsigned short*>(&ra[h]);
            const unsigned short* hb = reinterpret_cast<const unsigned short*>(&rb[h]);
            const int c0 = (vec + 4 * h) * 8;
            _Pragma("unroll") for (int e = 0; e < 8; ++e) {
                a_tiles[s & 1][(c0 + e) * TILE_LD + row] = ha[e];
                b_tiles[s & 1][(c0 + e) * TILE_LD + row] = hb[e];
            }
        }
    }
    __syncthreads();
}
float* part = reinterpret_cast<float*>(partial.data) + ((size_t)chunk * volume + k) * c_a * c_b;
_Pragma("unroll") for (int i = 0; i < 2; ++i)
_Pragma("unroll") for (int j = 0; j < 4; ++j)
_Pragma("unroll") for (int h = 0; h < 2; ++h) {
    const int ca = ta * 64 + wm + i * 16 + gid + h * 8;
    const int cb = tb * 64 + wn + j * 8 + tig * 2;
    *reinterpret_cast<float2*>(&part[(size_t)ca * c_b + cb]) =
        make_float2(acc[i][j][2 * h], acc[i][j][2 * h + 1]);
}
"""

_MMA_END = """
#undef MMA_TILE
#undef TILE_LD
"""

_MODULE_OPTIONS = {"enable_backward": False}


def _native(snippet: str, mma_type: str, stub):
    """``stub`` (a typed Warp function signature) as a native function running ``snippet`` with
    the mma / cvt type ``mma_type`` ("f16", "bf16") filled in."""
    stub.__name__ = stub.__qualname__ = f"{stub.__name__}_{mma_type}"
    return wp.func_native(snippet.replace("{t}", mma_type) + _MMA_END)(stub)


@functools.cache
def _gather_gemm_kernel(dtype: torch.dtype):
    t, mma_type = _TYPES[dtype]

    def gather_gemm_block(src: wp.array2d(dtype=t), table: wp.array2d(dtype=wp.int32),
                          weight_t: wp.array3d(dtype=t), out: wp.array2d(dtype=t), mb: int, nb: int): ...

    block = _native(_GATHER_GEMM, mma_type, gather_gemm_block)

    @wp.kernel(module="unique", module_options={**_MODULE_OPTIONS, "block_dim": GEMM_THREADS})
    def gather_gemm(src: wp.array2d(dtype=t), table: wp.array2d(dtype=wp.int32),
                    weight_t: wp.array3d(dtype=t), out: wp.array2d(dtype=t)):
        mb, nb = wp.tid()
        block(src, table, weight_t, out, mb, nb)
    return gather_gemm


@functools.cache
def _weight_grad_kernel(dtype: torch.dtype):
    t, mma_type = _TYPES[dtype]

    def weight_grad_block(a: wp.array2d(dtype=t), b: wp.array2d(dtype=t),
                          table: wp.array2d(dtype=wp.int32), gather_a: int, chunk_rows: int,
                          partial: wp.array4d(dtype=wp.float32), k: int, tile: int, chunk: int): ...

    block = _native(_WEIGHT_GRAD, mma_type, weight_grad_block)

    @wp.kernel(module="unique", module_options={**_MODULE_OPTIONS, "block_dim": GRAD_THREADS})
    def weight_grad(a: wp.array2d(dtype=t), b: wp.array2d(dtype=t), table: wp.array2d(dtype=wp.int32),
                    gather_a: int, chunk_rows: int, partial: wp.array4d(dtype=wp.float32)):
        k, tile, chunk = wp.tid()
        block(a, b, table, gather_a, chunk_rows, partial, k, tile, chunk)
    return weight_grad


def supports(c_in: int, c_out: int, dtype: torch.dtype, device: torch.device) -> bool:
    """Whether the kernels here take a conv of these channels, dtype and device."""
    return (device.type == "cuda" and dtype in _TYPES
            and c_in % CHANNEL_MULTIPLE == 0 and c_out % CHANNEL_MULTIPLE == 0)


def _check(table: torch.Tensor, *feats: torch.Tensor) -> None:
    """Raise ValueError unless the kernels take these tensors (same CUDA device and 16-bit dtype,
    channels multiples of 64, 16-byte aligned rows, an int32 [M, K] table)."""
    if table.dtype != torch.int32 or table.dim() != 2 or not table.is_contiguous():
        raise ValueError(f"mma conv: the table must be a contiguous int32 [M, K], got "
                         f"{table.dtype} {tuple(table.shape)}")
    for x in feats:
        if not supports(x.shape[1], CHANNEL_MULTIPLE, x.dtype, x.device) or x.device != table.device:
            raise ValueError(f"mma conv takes fp16 / bf16 CUDA rows of a multiple of "
                             f"{CHANNEL_MULTIPLE} channels on the table's device, got {x.dtype} "
                             f"{tuple(x.shape)} on {x.device}")
        if x.dtype != feats[0].dtype or not x.is_contiguous() or x.data_ptr() % 16:
            raise ValueError("mma conv: the rows must share one dtype, be contiguous and 16-byte aligned")


def gather_gemm(src: torch.Tensor, table: torch.Tensor, weight_t: torch.Tensor) -> torch.Tensor:
    """[M, C_dst] in src's dtype: ``out[m] = sum_k src[table[m, k]] @ weight_t[k].T`` (fp32 sums).

    src [N, C_src], table int32 [M, K] (entries outside [0, N) are misses), weight_t [K, C_dst,
    C_src] (each offset's weight transposed; contiguous copy made here)."""
    volume, c_dst, c_src = weight_t.shape
    weight_t = weight_t.contiguous()
    _check(table, src, weight_t.view(volume * c_dst, c_src))
    if table.shape[1] != volume or src.shape[1] != c_src or c_dst % GEMM_COLS:
        raise ValueError(f"mma conv: table {tuple(table.shape)}, src {tuple(src.shape)} and weight_t "
                         f"{tuple(weight_t.shape)} do not agree")
    out = src.new_empty(table.shape[0], c_dst)
    grid = (-(-table.shape[0] // GEMM_ROWS), c_dst // GEMM_COLS)
    launch(_gather_gemm_kernel(src.dtype), grid, [src, table, weight_t, out], src.device,
           block_dim=GEMM_THREADS)
    return out


def weight_grad(a: torch.Tensor, b: torch.Tensor, table: torch.Tensor, gather_a: bool) -> torch.Tensor:
    """float32 [K, C_a, C_b]: ``grad[k] = sum_m a_m^T b_m`` over the table's rows m, with
    ``a_m = a[table[m, k]]``, ``b_m = b[m]`` when ``gather_a``, else ``a_m = a[m]``, ``b_m =
    b[table[m, k]]`` (misses: zero rows). a [N_a, C_a], b [N_b, C_b], table int32 [M, K]."""
    _check(table, a, b)
    m_rows, volume = table.shape
    chunks = max(1, -(-m_rows // GRAD_CHUNK_ROWS))
    partial = torch.empty(chunks, volume, a.shape[1], b.shape[1], dtype=torch.float32, device=a.device)
    tiles = (a.shape[1] // GRAD_TILE) * (b.shape[1] // GRAD_TILE)
    launch(_weight_grad_kernel(a.dtype), (volume, tiles, chunks),
           [a, b, table, int(gather_a), GRAD_CHUNK_ROWS, partial], a.device, block_dim=GRAD_THREADS)
    return partial.sum(0)

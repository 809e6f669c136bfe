"""Gathered GEMMs on tensor cores: the gather layout's conv and gradients without gathered rows.

The gather layout (:mod:`kernels.sparse.functional`) multiplies a table's partner rows by the
kernel: ``out[m] = sum_k src[table[m, k]] @ W[k]`` (table int32 [M, K], a miss: an index outside
``[0, len(src))``). Done with torch, the partners are first gathered into a [rows, K*C] buffer
that the GEMM then reads: twice the bytes of that buffer through memory, around the GEMM. The two
CUDA kernels here read the partner rows straight into shared memory instead, and multiply them
there on the tensor cores (PTX ``mma.sync`` m16n8k16, fp16 or bf16 inputs, fp32 sums), written
as Warp kernels whose block body is a native CUDA snippet (``wp.func_native``, compiled by Warp's
NVRTC like any Warp kernel):

- :func:`gather_gemm`: ``out[m] = sum_k src[table[m, k]] @ weight_t[k].T`` (+ a bias, then a ReLU,
  if asked: inference's folded conv + BatchNorm + ReLU in one kernel), a block of 128 rows x 64 or
  128 output channels per CUDA block (256 threads), the K offsets and C_src channels walked in
  steps of ``GEMM_STEP_CHANNELS`` channels, each step's partner rows and weights copied into
  shared memory by ``cp.async`` a few steps ahead of their multiply (a ring of those steps' tiles
  in dynamic shared memory, fragments read by ``ldmatrix``), each row's partners read an offset
  ahead of the copies that use them;
- :func:`weight_grad`: ``grad[k] = sum_m a[m]^T b[m]`` where one of ``a`` / ``b`` is read through
  ``table[:, k]`` (the other at row m), a 64 or 128 square block of ``grad[k]`` per CUDA block over
  one chunk of rows, in steps of ``GRAD_STEP_ROWS`` rows copied by ``cp.async`` into the
  same kind of ring, a step's rows read two issues and their partners one issue ahead of its
  copies; the chunks' partial sums are added by torch (deterministic, no atomics).

Both take the rows in a given order (``KernelMap.out_order`` / ``in_order``: grouped by their
offsets with a partner) and skip the multiply of a step where no row of the block has a partner
(the step's barrier is a block-wide vote). CUDA GPUs of compute capability 8.0 or newer only,
channels multiples of 64 (:func:`supports`), rows 16-byte aligned. ``python -m bench.mma_conv``
times them against the torch way.
"""
# (no ``from __future__ import annotations``: Warp evaluates the kernels' annotations, which name
# variables of the enclosing factory)
import functools

import torch
import warp as wp  # kernels are only defined here; runtime.launch initialises Warp on first use

from ..runtime import cuda_index, launch, require_cuda_arch

CHANNEL_MULTIPLE = 64   # C_src, C_dst of every GEMM here are multiples of this
THREADS = 256           # per CUDA block, both kernels: 8 warps
GEMM_ROWS = 128         # gather_gemm's block: 128 rows x 64 or 128 output channels
GEMM_STEP_CHANNELS = 64  # gather_gemm's step: this many channels of one offset (32 or 64)
GRAD_STEP_ROWS = 64     # weight_grad's step: this many rows (32 or 64)
# (64 and 64: twice the multiplies a barrier and vote of 32. H200, 2026-12-24, `bench.step_ab` on
# the `scannet` batch-16 fp16 step: 48.96 ms of device time a step against 53.05 with 32 channels
# and 52.13 with 32 rows; `bench.mma_conv --against` the 32 / 32 module: forward 1.12-1.34x,
# weight gradient of 128 channels 1.18-1.25x, of 64 channels about even)
MAX_STAGES = 4          # steps of tiles a kernel keeps in flight at most (dynamic shared memory)
BLOCK_SHARED_BYTES = 108 * 1024  # ... in at most this much a block: two blocks fit an SM's 228 KiB
GRAD_CHUNK_ROWS = 8192  # rows one weight_grad block sums at most (partial sums: M / this x K x C x C fp32)
MIN_GRAD_CHUNK_ROWS = 512  # ... and at least, where fewer blocks would leave SMs idle
MIN_BLOCKS_PER_SM = 2   # a grid of fewer blocks takes smaller ones: gather_gemm 64 output channels,
                        # weight_grad fewer rows (a small level's convs, a 1x1 conv's one offset)
MIN_CUDA_ARCH = 80      # mma.sync m16n8k16 and the bf16 conversions need sm_80 (A100) or newer

_TYPES = {torch.float16: (wp.float16, "f16"), torch.bfloat16: (wp.bfloat16, "bf16")}
# per mma type: ``TO_F32(f, u)`` sets float f to the 16-bit value whose bits are unsigned short u
_TO_F32 = {"f16": '#define TO_F32(f, u) asm("cvt.f32.f16 %0, %1;" : "=f"(f) : "h"(u))\n',
           "bf16": "#define TO_F32(f, u) f = __uint_as_float(((unsigned)(u)) << 16)\n"}

# The pieces both snippets share. A warp multiplies an (MI x 16) x (NJ x 8) part of its block's
# product in mma tiles of 16 x 8: ``acc[i][j][0..3]`` holds rows (i * 16 + gid, + 8) and columns
# (j * 8 + 2 * tig, + 1) of it. ``MMA(i, j)`` adds fragment af[i] (16 x 16) times bf[j] (16 x 8).
_MMA = """
#define MMA(i, j)                                                                                \\
    asm volatile("mma.sync.aligned.m16n8k16.row.col.f32.{t}.{t}.f32 "                            \\
                 "{%0,%1,%2,%3}, {%4,%5,%6,%7}, {%8,%9}, {%0,%1,%2,%3};"                         \\
                 : "+f"(acc[i][j][0]), "+f"(acc[i][j][1]), "+f"(acc[i][j][2]), "+f"(acc[i][j][3]) \\
                 : "r"(af[i][0]), "r"(af[i][1]), "r"(af[i][2]), "r"(af[i][3]),                   \\
                   "r"(bf[j][0]), "r"(bf[j][1]))
// four 8 x 8 matrices of 16-bit values from shared memory into d[0..3], lanes 8 q .. 8 q + 7
// addressing the rows of matrix q; _T transposes each
#define SHARED_ADDRESS(p) static_cast<unsigned>(__cvta_generic_to_shared(p))
#define LDMATRIX(d, p)                                                                           \\
    asm volatile("ldmatrix.sync.aligned.m8n8.x4.shared.b16 {%0,%1,%2,%3}, [%4];"                  \\
                 : "=r"(d[0]), "=r"(d[1]), "=r"(d[2]), "=r"(d[3]) : "r"(SHARED_ADDRESS(p)))
#define LDMATRIX_T(d, p)                                                                         \\
    asm volatile("ldmatrix.sync.aligned.m8n8.x4.trans.shared.b16 {%0,%1,%2,%3}, [%4];"            \\
                 : "=r"(d[0]), "=r"(d[1]), "=r"(d[2]), "=r"(d[3]) : "r"(SHARED_ADDRESS(p)))
// 16 bytes from global to shared memory without registers (``bytes`` 0: 16 zero bytes), one
// commit group a step, and the wait for the group of the step STAGES - 2 groups back
#define CP_ASYNC16(dst, src_ptr, bytes)                                                          \\
    asm volatile("cp.async.cg.shared.global [%0], [%1], 16, %2;"                                 \\
                 :: "r"(SHARED_ADDRESS(dst)), "l"(src_ptr), "r"(bytes))
#define CP_COMMIT() asm volatile("cp.async.commit_group;")
#define CP_WAIT_STAGE() asm volatile("cp.async.wait_group %0;" :: "n"(STAGES - 2))
const int lane = threadIdx.x & 31, warp_id = threadIdx.x >> 5;
const int gid = lane >> 2, tig = lane & 3;
float acc[MI][NJ][4];
unsigned af[MI][4], bf[NJ][2];
_Pragma("unroll") for (int i = 0; i < MI; ++i)
_Pragma("unroll") for (int j = 0; j < NJ; ++j)
_Pragma("unroll") for (int e = 0; e < 4; ++e) acc[i][j][e] = 0.0f;
const uint4 zero4 = make_uint4(0u, 0u, 0u, 0u);
// the end of a snippet's ISSUE_NEXT(), which copies step ``issued`` into its ``stage`` and sets
// ``has`` (a row of this thread has a partner in it): the bit kept, the count, the commit group
#define ISSUED()                                                                                 \\
    has_bits = (has_bits & ~(1u << stage)) | ((unsigned)has << stage);                           \\
    ++issued;                                                                                    \\
    CP_COMMIT();
"""

# Both snippets' pipeline, after their ISSUE_NEXT(): the first STAGES - 1 steps issued, then per
# step s the wait for its copies, the block's vote on it and the next step's issue; the snippet
# goes on with the multiply of step s where ``busy``.
_PIPELINE = """
_Pragma("unroll") for (int st = 0; st < STAGES - 1; ++st) ISSUE_NEXT()
for (int s = 0; s < steps; ++s) {
    CP_WAIT_STAGE();  // this thread's copies of step s have landed
    // every thread's copies of step s are visible and every warp is done with step s - 1,
    // whose stage the next copies overwrite; the vote: whether a row has a partner in step s
    const int busy = __syncthreads_or((has_bits >> (s % STAGES)) & 1u);
    ISSUE_NEXT()
"""

# out[m] = sum_k src[table[m, k]] @ weight_t[k].T for the block (mb, nb): rows order[mb * 128 ..],
# output channels nb * BN ..; 8 warps as 4 (rows) x 2 (channels). Per step KC (32 or 64) channels
# of one offset: a row's KC / 8 vectors of 8 channels are copied by KC / 8 consecutive threads,
# thread t copying vector t % (KC / 8) of rows t / (KC / 8) + p * RSTEP (RSTEP = 2048 / KC rows
# apart, p < 128 / RSTEP) and of the output channels' weights likewise, STAGES - 1 steps ahead
# (one cp.async group a step; a miss copies zeros); a step none of the rows has a partner in is
# not multiplied. Tiles stored [row][KC + 8 halves] (the 8 of padding put the 8 rows of each
# ldmatrix on distinct banks), read into fragments by ldmatrix.
_GATHER_GEMM = _MMA + """
#define LD (KC + 8)
#define VPR (KC / 8)
#define RSTEP (256 / VPR)
#define RP (128 / RSTEP)
// STAGES steps of tiles in the dynamic shared memory the kernel reserved (``tile_empty``)
extern __shared__ __align__(16) unsigned short gemm_tiles[];
unsigned short* a_tiles = gemm_tiles;                       // [STAGES][128 * LD]
unsigned short* b_tiles = gemm_tiles + STAGES * 128 * LD;   // [STAGES][BN * LD]
__shared__ int block_rows[128];
if (threadIdx.x < 128) {
    const int r = mb * 128 + threadIdx.x;
    block_rows[threadIdx.x] = r < table.shape[0] ? order.data[r] : -1;
}
__syncthreads();
const int n_src = src.shape[0], c_src = src.shape[1];
const int m_rows = table.shape[0], volume = table.shape[1], c_dst = out.shape[1];
const int wm = (warp_id >> 1) * 32, wn = (warp_id & 1) * (BN / 2);
const int row = threadIdx.x / VPR, vec = threadIdx.x % VPR;
const int row_vecs = c_src >> 3, chunks = c_src / KC, steps = volume * chunks;
const uint4* src_v = reinterpret_cast<const uint4*>(src.data);
const uint4* w_v = reinterpret_cast<const uint4*>(weight_t.data);
const int* tab = reinterpret_cast<const int*>(table.data);
// rows rows_p[p] of this thread's copies; their partners at the offset of the step issued next
// (partner[p]) and at the offset after it (next_partner[p]), read an offset ahead of the copies
// that use them
#define PARTNER(m, kk) ((m) >= 0 && (kk) < volume ? tab[(size_t)(m) * volume + (kk)] : -1)
int rows_p[RP], partner[RP], next_partner[RP];
_Pragma("unroll") for (int p = 0; p < RP; ++p) {
    rows_p[p] = block_rows[row + p * RSTEP];
    partner[p] = PARTNER(rows_p[p], 0);
    next_partner[p] = PARTNER(rows_p[p], 1);
}
int k = 0, chunk = 0, issued = 0;  // the offset and the KC channels of step ``issued``, issued next
unsigned has_bits = 0;  // bit (t % STAGES): whether a row of this thread has a partner in step t
// the copies of step ``issued`` into its stage (a miss copies 16 zero bytes), one commit group a
// call (empty past the last step: the group count stays one a step)
#define ISSUE_NEXT()                                                                             \\
    {                                                                                            \\
        const int stage = issued % STAGES;                                                       \\
        int has = 0;                                                                             \\
        if (issued < steps) {                                                                    \\
            const int v = chunk * VPR + vec;                                                     \\
            unsigned short* a_st = a_tiles + stage * (128 * LD);                                 \\
            unsigned short* b_st = b_tiles + stage * (BN * LD);                                  \\
            _Pragma("unroll") for (int p = 0; p < RP; ++p) {                                     \\
                const bool hit = partner[p] >= 0 && partner[p] < n_src;                          \\
                has |= hit;                                                                      \\
                CP_ASYNC16(a_st + (row + p * RSTEP) * LD + vec * 8,                              \\
                           hit ? src_v + (size_t)partner[p] * row_vecs + v : src_v,              \\
                           hit ? 16 : 0);                                                        \\
            }                                                                                    \\
            const size_t wk = (size_t)(mirror ? volume - 1 - k : k) * c_dst + nb * BN;          \\
            _Pragma("unroll") for (int h = 0; h < BN / RSTEP; ++h)                               \\
                CP_ASYNC16(b_st + (row + RSTEP * h) * LD + vec * 8,                              \\
                           w_v + (wk + row + RSTEP * h) * row_vecs + v, 16);                     \\
            if (++chunk == chunks && ++k < volume) {                                             \\
                chunk = 0;                                                                       \\
                _Pragma("unroll") for (int p = 0; p < RP; ++p) {                                 \\
                    partner[p] = next_partner[p];                                                \\
                    next_partner[p] = PARTNER(rows_p[p], k + 1);                                 \\
                }                                                                                \\
            }                                                                                    \\
        }                                                                                        \\
        ISSUED();                                                                                \\
    }
""" + _PIPELINE + """    if (busy) {
        const unsigned short* a_tile = a_tiles + (s % STAGES) * (128 * LD);
        const unsigned short* b_tile = b_tiles + (s % STAGES) * (BN * LD);
        _Pragma("unroll") for (int ks = 0; ks < KC; ks += 16) {
            // a: matrix q of af[i] holds rows + 8 (q % 2), channels + 8 (q / 2); b (stored
            // [output channel][channel]): matrix q holds bf[j + q / 2][q % 2]
            _Pragma("unroll") for (int i = 0; i < MI; ++i)
                LDMATRIX(af[i], a_tile + (wm + i * 16 + (lane & 7) + ((lane >> 3) & 1) * 8) * LD
                                + ks + (lane >> 4) * 8);
            _Pragma("unroll") for (int j = 0; j < NJ; j += 2) {
                unsigned d[4];
                LDMATRIX(d, b_tile + (wn + j * 8 + (lane & 7) + (lane >> 4) * 8) * LD
                            + ks + ((lane >> 3) & 1) * 8);
                bf[j][0] = d[0]; bf[j][1] = d[1]; bf[j + 1][0] = d[2]; bf[j + 1][1] = d[3];
            }
            _Pragma("unroll") for (int i = 0; i < MI; ++i)
            _Pragma("unroll") for (int j = 0; j < NJ; ++j) MMA(i, j);
        }
    }
}
asm volatile("cp.async.wait_all;");
#undef ISSUE_NEXT
// the epilogue: + bias (its 16-bit values added to the fp32 sums), ReLU, one rounding to 16 bits
unsigned* out_u = reinterpret_cast<unsigned*>(out.data);
const unsigned short* bias_u = reinterpret_cast<const unsigned short*>(bias.data);
const bool has_bias = bias.shape[0] > 0;
_Pragma("unroll") for (int j = 0; j < NJ; ++j) {
    const int n = nb * BN + wn + j * 8 + tig * 2;
    float b0 = 0.0f, b1 = 0.0f;
    if (has_bias) {
        TO_F32(b0, bias_u[n]);
        TO_F32(b1, bias_u[n + 1]);
    }
    _Pragma("unroll") for (int i = 0; i < MI; ++i)
    _Pragma("unroll") for (int h = 0; h < 2; ++h) {
        const int m = block_rows[wm + i * 16 + gid + h * 8];
        if (m >= 0) {
            float v0 = acc[i][j][2 * h] + b0, v1 = acc[i][j][2 * h + 1] + b1;
            if (relu) {
                v0 = fmaxf(v0, 0.0f);
                v1 = fmaxf(v1, 0.0f);
            }
            unsigned packed;
            asm("cvt.rn.{t}x2.f32 %0, %1, %2;" : "=r"(packed) : "f"(v1), "f"(v0));
            out_u[((size_t)m * c_dst + n) >> 1] = packed;
        }
    }
}
#undef PARTNER
#undef LD
#undef VPR
#undef RSTEP
#undef RP
"""

# partial[chunk, k] (the TA x TB block tile (ta, tb) of C_a x C_b) = sum over the chunk's rows m
# of a_row(m)^T b_row(m), one of them read through table[m, k]; 8 warps as 2 (C_a) x 4 (C_b).
# Per step ROWS (GRAD_STEP_ROWS) rows of both, stored as they are ([row][channel], padded by 8
# halves), and read into mma fragments transposed by ldmatrix (.trans): the rows are the sum's
# dimension.
_WEIGHT_GRAD = _MMA + """
#define LA (TA + 8)
#define LB (TB + 8)
// STAGES steps of tiles in the dynamic shared memory the kernel reserved (``tile_empty``)
extern __shared__ __align__(16) unsigned short grad_tiles[];
unsigned short* a_tiles = grad_tiles;                        // [STAGES][ROWS * LA]
unsigned short* b_tiles = grad_tiles + STAGES * ROWS * LA;   // [STAGES][ROWS * LB]
const int n_a = a.shape[0], c_a = a.shape[1], n_b = b.shape[0], c_b = b.shape[1];
const int m_rows = table.shape[0], volume = table.shape[1];
const int tiles_b = c_b / TB, ta = tile / tiles_b, tb = tile - ta * tiles_b;
const int wm = (warp_id >> 2) * (TA / 2), wn = (warp_id & 3) * (TB / 4);
const int a_vecs = c_a >> 3, b_vecs = c_b >> 3;
const uint4* a_v = reinterpret_cast<const uint4*>(a.data);
const uint4* b_v = reinterpret_cast<const uint4*>(b.data);
const int* tab = reinterpret_cast<const int*>(table.data);
const int first = chunk * chunk_rows;
const int last = min(m_rows, first + chunk_rows);
const int steps = last > first ? (int)((unsigned)(last - first + ROWS - 1) / ROWS) : 0;
const int n_partner = gather_a ? n_a : n_b;
// Operand x (T channels a block, the block's tile t of them) of step s: this thread's vectors h
// (8 channels each) of rows q / (T / 8), read at row m or (gathered) at m's partner; a row
// without a partner at offset k adds nothing, so both of its operands copy as zeros. Each issue
// copies step t's vectors (cp.async, STAGES - 1 steps ahead of their multiply), finds the read
// index of step t + 1 (m or its partner, -1 for none: ``table``) and the rows m of step t + 2
// (``order``): no copy waits on the index reads before it.
#define FETCH_ROWS(rows, T, s)                                                                   \\
    _Pragma("unroll") for (int h = 0; h < ROWS * T / 2048; ++h) {                                \\
        const int r = first + (s) * ROWS + (threadIdx.x + 256 * h) / (T / 8);                    \\
        rows[h] = r < last ? order.data[r] : -1;                                                 \\
    }
#define FETCH_INDEX(index, rows, T, gathered)                                                    \\
    _Pragma("unroll") for (int h = 0; h < ROWS * T / 2048; ++h) {                                \\
        const int m = rows[h], partner = m >= 0 ? tab[(size_t)m * volume + k] : -1;              \\
        index[h] = partner >= 0 && partner < n_partner ? ((gathered) ? partner : m) : -1;        \\
    }
#define COPY_VECTORS(tiles, L, index, T, x_v, x_vecs, t)                                         \\
    _Pragma("unroll") for (int h = 0; h < ROWS * T / 2048; ++h) {                                \\
        const int q = threadIdx.x + 256 * h;                                                     \\
        has |= index[h] >= 0;                                                                    \\
        CP_ASYNC16(tiles + (q / (T / 8)) * L + (q % (T / 8)) * 8,                                \\
                   index[h] >= 0 ? x_v + (size_t)index[h] * x_vecs + t * (T / 8) + q % (T / 8) : x_v, \\
                   index[h] >= 0 ? 16 : 0);                                                      \\
    }
int rows_a[ROWS * TA / 2048], rows_b[ROWS * TB / 2048];
int index_a[ROWS * TA / 2048], index_b[ROWS * TB / 2048];
FETCH_ROWS(rows_a, TA, 0)
FETCH_ROWS(rows_b, TB, 0)
FETCH_INDEX(index_a, rows_a, TA, gather_a)
FETCH_INDEX(index_b, rows_b, TB, !gather_a)
FETCH_ROWS(rows_a, TA, 1)
FETCH_ROWS(rows_b, TB, 1)
int issued = 0;         // the step issued next
unsigned has_bits = 0;  // bit (t % STAGES): whether a row of this thread has a partner in step t
#define ISSUE_NEXT()                                                                             \\
    {                                                                                            \\
        const int stage = issued % STAGES;                                                       \\
        int has = 0;                                                                             \\
        if (issued < steps) {                                                                    \\
            COPY_VECTORS(a_tiles + stage * (ROWS * LA), LA, index_a, TA, a_v, a_vecs, ta)        \\
            COPY_VECTORS(b_tiles + stage * (ROWS * LB), LB, index_b, TB, b_v, b_vecs, tb)        \\
            FETCH_INDEX(index_a, rows_a, TA, gather_a)                                           \\
            FETCH_INDEX(index_b, rows_b, TB, !gather_a)                                          \\
            FETCH_ROWS(rows_a, TA, issued + 2)                                                   \\
            FETCH_ROWS(rows_b, TB, issued + 2)                                                   \\
        }                                                                                        \\
        ISSUED();                                                                                \\
    }
""" + _PIPELINE + """    if (busy) {
        const unsigned short* a_tile = a_tiles + (s % STAGES) * (ROWS * LA);
        const unsigned short* b_tile = b_tiles + (s % STAGES) * (ROWS * LB);
        _Pragma("unroll") for (int ks = 0; ks < ROWS; ks += 16) {
            // lanes 8 q .. 8 q + 7 address the rows of 8 x 8 matrix q: a: (rows + 8 (q / 2),
            // channels + 8 (q % 2)) -> af[i][q]; b: (rows + 8 (q % 2), channels + 8 (q / 2)) ->
            // bf[j + q / 2][q % 2]
            _Pragma("unroll") for (int i = 0; i < MI; ++i)
                LDMATRIX_T(af[i], a_tile + (ks + (lane & 7) + ((lane >> 4) << 3)) * LA
                                  + wm + i * 16 + ((lane >> 3) & 1) * 8);
            _Pragma("unroll") for (int j = 0; j < NJ; j += 2) {
                unsigned d[4];
                LDMATRIX_T(d, b_tile + (ks + (lane & 7) + ((lane >> 3) & 1) * 8) * LB
                              + wn + j * 8 + (lane >> 4) * 8);
                bf[j][0] = d[0]; bf[j][1] = d[1]; bf[j + 1][0] = d[2]; bf[j + 1][1] = d[3];
            }
            _Pragma("unroll") for (int i = 0; i < MI; ++i)
            _Pragma("unroll") for (int j = 0; j < NJ; ++j) MMA(i, j);
        }
    }
}
asm volatile("cp.async.wait_all;");
float* part = reinterpret_cast<float*>(partial.data)
            + ((size_t)chunk * volume + (mirror ? volume - 1 - k : k)) * c_a * c_b;
_Pragma("unroll") for (int i = 0; i < MI; ++i)
_Pragma("unroll") for (int j = 0; j < NJ; ++j)
_Pragma("unroll") for (int h = 0; h < 2; ++h) {
    const int ca = ta * TA + wm + i * 16 + gid + h * 8;
    const int cb = tb * TB + wn + j * 8 + tig * 2;
    *reinterpret_cast<float2*>(&part[(size_t)ca * c_b + cb]) =
        make_float2(acc[i][j][2 * h], acc[i][j][2 * h + 1]);
}
#undef ISSUE_NEXT
#undef COPY_VECTORS
#undef FETCH_INDEX
#undef FETCH_ROWS
#undef LB
#undef LA
"""

# (each CUDA block runs one tile: ``runtime.launch`` never caps Warp's grid, max_blocks 0, so the
# grid-stride loop Warp wraps around a kernel body runs once and no block rewrites its shared
# row list while another of its threads still reads it)
_MODULE_OPTIONS = {"enable_backward": False, "block_dim": THREADS}


def _native(snippet: str, mma_type: str, constants: dict, stub):
    """``stub`` (a typed Warp function signature) as a native function running ``snippet`` with
    the mma / cvt type ``mma_type`` ("f16", "bf16") filled in and ``constants`` defined."""
    name = "_".join([stub.__name__, mma_type] + [f"{k}{v}" for k, v in constants.items()])
    stub.__name__ = stub.__qualname__ = name
    defines = _TO_F32[mma_type] + "".join(f"#define {k} {v}\n" for k, v in constants.items())
    undefs = "".join(f"#undef {k}\n" for k in (*constants, "MMA", "TO_F32", "SHARED_ADDRESS",
                                                  "LDMATRIX", "LDMATRIX_T", "CP_ASYNC16",
                                                  "CP_COMMIT", "CP_WAIT_STAGE", "ISSUED"))
    return wp.func_native(defines + snippet.replace("{t}", mma_type) + undefs)(stub)


def _tile(channels: int) -> int:
    """A block's tile of these channels: 128 where they divide, else 64."""
    return 128 if channels % 128 == 0 else 64


@functools.lru_cache(maxsize=16)
def _sm_count(device_index: int) -> int:
    """CUDA device ``device_index``'s number of SMs (read once)."""
    return torch.cuda.get_device_properties(device_index).multi_processor_count


def _min_blocks(device: torch.device) -> int:
    """Blocks a grid needs on ``device`` to keep :data:`MIN_BLOCKS_PER_SM` per SM."""
    return MIN_BLOCKS_PER_SM * _sm_count(cuda_index(device))


def _gemm_cols(row_blocks: int, c_dst: int, device: torch.device) -> int:
    """gather_gemm's output channels a block over ``row_blocks`` blocks of GEMM_ROWS rows:
    :func:`_tile`'s, 64 where 128 leaves the grid short of :func:`_min_blocks` (twice the blocks,
    each reading its rows' partners once more)."""
    cols = _tile(c_dst)
    if cols == 128 and row_blocks * (c_dst // cols) < _min_blocks(device):
        return 64
    return cols


def _grad_chunk_rows(m_rows: int, blocks_per_chunk: int, device: torch.device) -> int:
    """Rows one weight_grad block sums: the most that still split ``m_rows`` into chunks enough for
    :func:`_min_blocks` (each chunk ``blocks_per_chunk`` blocks: offsets x tiles), rounded up to a
    multiple of 64 and kept in [MIN_GRAD_CHUNK_ROWS, GRAD_CHUNK_ROWS]."""
    chunks = max(1, -(-_min_blocks(device) // blocks_per_chunk))
    rows = -(-m_rows // chunks)
    return max(MIN_GRAD_CHUNK_ROWS, min(GRAD_CHUNK_ROWS, -(-rows // 64) * 64))


def _stages(stage_bytes: int) -> int:
    """Steps of tiles of ``stage_bytes`` a kernel keeps in flight: the most, up to MAX_STAGES, that
    fit BLOCK_SHARED_BYTES, and at least the two its pipeline needs (past that budget if need be:
    then one block an SM)."""
    return max(2, min(MAX_STAGES, BLOCK_SHARED_BYTES // stage_bytes))


@functools.cache
def _gather_gemm_kernel(dtype: torch.dtype, cols: int, step_channels: int):
    t, mma_type = _TYPES[dtype]

    def gather_gemm_block(src: wp.array2d(dtype=t), table: wp.array2d(dtype=wp.int32),
                          order: wp.array(dtype=wp.int32), weight_t: wp.array3d(dtype=t),
                          bias: wp.array(dtype=t), relu: int, mirror: int, out: wp.array2d(dtype=t),
                          mb: int, nb: int): ...

    # the snippet's tiles: steps of 128 rows and ``cols`` weight rows, each row ``step_channels``
    # halves + 8 of padding, 2 bytes a half
    stage_bytes = (GEMM_ROWS + cols) * (step_channels + 8) * 2
    stages = _stages(stage_bytes)
    constants = {"BN": cols, "MI": 2, "NJ": cols // 16, "STAGES": stages, "KC": step_channels}
    block = _native(_GATHER_GEMM, mma_type, constants, gather_gemm_block)
    tile_words = stages * stage_bytes // 4

    @wp.kernel(module="unique", module_options=_MODULE_OPTIONS, launch_bounds=(THREADS, 2))
    def gather_gemm(src: wp.array2d(dtype=t), table: wp.array2d(dtype=wp.int32),
                    order: wp.array(dtype=wp.int32), weight_t: wp.array3d(dtype=t),
                    bias: wp.array(dtype=t), relu: int, mirror: int, out: wp.array2d(dtype=t)):
        mb, nb = wp.tid()
        # reserves the block's dynamic shared memory, which the snippet addresses itself
        tiles = wp.tile_empty(shape=(tile_words,), dtype=wp.float32, storage="shared")  # noqa: F841
        block(src, table, order, weight_t, bias, relu, mirror, out, mb, nb)
    return require_cuda_arch(gather_gemm, MIN_CUDA_ARCH)


@functools.cache
def _weight_grad_kernel(dtype: torch.dtype, tile_a: int, tile_b: int, rows: int):
    t, mma_type = _TYPES[dtype]

    def weight_grad_block(a: wp.array2d(dtype=t), b: wp.array2d(dtype=t),
                          table: wp.array2d(dtype=wp.int32), order: wp.array(dtype=wp.int32),
                          gather_a: int, mirror: int, chunk_rows: int,
                          partial: wp.array4d(dtype=wp.float32), k: int, tile: int, chunk: int): ...

    # the snippet's tiles: steps of ``rows`` rows of both operands (8 halves of padding each)
    stage_bytes = rows * (tile_a + 8 + tile_b + 8) * 2
    stages = _stages(stage_bytes)
    constants = {"TA": tile_a, "TB": tile_b, "MI": tile_a // 32, "NJ": tile_b // 32, "ROWS": rows,
                 "STAGES": stages}
    block = _native(_WEIGHT_GRAD, mma_type, constants, weight_grad_block)
    tile_words = stages * stage_bytes // 4

    @wp.kernel(module="unique", module_options=_MODULE_OPTIONS, launch_bounds=(THREADS, 2))
    def weight_grad(a: wp.array2d(dtype=t), b: wp.array2d(dtype=t), table: wp.array2d(dtype=wp.int32),
                    order: wp.array(dtype=wp.int32), gather_a: int, mirror: int, chunk_rows: int,
                    partial: wp.array4d(dtype=wp.float32)):
        chunk, tile, k = wp.tid()  # consecutive blocks: the offsets of one chunk, whose rows they share
        # reserves the block's dynamic shared memory, which the snippet addresses itself
        tiles = wp.tile_empty(shape=(tile_words,), dtype=wp.float32, storage="shared")  # noqa: F841
        block(a, b, table, order, gather_a, mirror, chunk_rows, partial, k, tile, chunk)
    return require_cuda_arch(weight_grad, MIN_CUDA_ARCH)


def every_kernel() -> list:
    """Every kernel of this module (each dtype and block shape): CUDA-only, so a CPU run never
    defines them; ``python -m tun3d.precompile`` compiles them ahead of time."""
    tiles = (64, 128)
    return [kernel for dtype in _TYPES
            for kernel in ([_gather_gemm_kernel(dtype, cols, GEMM_STEP_CHANNELS) for cols in tiles]
                           + [_weight_grad_kernel(dtype, a, b, GRAD_STEP_ROWS)
                              for a in tiles for b in tiles])]


@functools.lru_cache(maxsize=16)
def _arch(device_index: int) -> int:
    """CUDA device ``device_index``'s architecture, compute capability x 10 (read once)."""
    major, minor = torch.cuda.get_device_capability(device_index)
    return 10 * major + minor


def supports_channels(c_in: int, c_out: int, dtype: torch.dtype) -> bool:
    """Whether the kernels here take a conv of these channels and dtype (16-bit, whole blocks of
    CHANNEL_MULTIPLE channels), on whichever GPU :func:`supports` them."""
    return dtype in _TYPES and c_in % CHANNEL_MULTIPLE == 0 and c_out % CHANNEL_MULTIPLE == 0


def supports(c_in: int, c_out: int, dtype: torch.dtype, device: torch.device) -> bool:
    """Whether the kernels here take a conv of these channels and dtype on ``device`` (a CUDA GPU
    of compute capability 8.0 or newer)."""
    if device.type != "cuda" or not supports_channels(c_in, c_out, dtype):
        return False
    return _arch(cuda_index(device)) >= MIN_CUDA_ARCH


def multiplied_rows(table: torch.Tensor, order: torch.Tensor, n_src: int) -> int:
    """The rows :func:`gather_gemm` multiplies for ``table`` (int32 [M, K]; entries outside
    [0, n_src) are misses) with its rows in ``order``: GEMM_ROWS for each block of rows and
    offset at which one of the block's rows has a partner (the kernel skips the others), on any
    device; waits for it."""
    hit = ((table >= 0) & (table < n_src)).index_select(0, order.long())
    hit = torch.cat([hit, hit.new_zeros(-hit.shape[0] % GEMM_ROWS, hit.shape[1])])
    return int(hit.view(-1, GEMM_ROWS, hit.shape[1]).any(1).sum()) * GEMM_ROWS


def _rows_problem(rows: tuple, device: torch.device) -> str | None:
    """Why the kernels cannot take ``rows`` (tensors [N, C] read as operands, on ``device``), or
    None: fp16 / bf16 on a CUDA GPU of compute capability 8.0 or newer, channels multiples of 64,
    one dtype, contiguous, 16-byte aligned."""
    for x in rows:
        if not supports(x.shape[1], CHANNEL_MULTIPLE, x.dtype, x.device) or x.device != device:
            return (f"mma conv takes fp16 / bf16 CUDA rows of a multiple of {CHANNEL_MULTIPLE} "
                    f"channels on the table's device (compute capability {MIN_CUDA_ARCH // 10}."
                    f"{MIN_CUDA_ARCH % 10} or newer), got {x.dtype} {tuple(x.shape)} on {x.device}")
        if x.dtype != rows[0].dtype or not x.is_contiguous() or x.data_ptr() % 16:
            return "mma conv: the rows must share one dtype, be contiguous and 16-byte aligned"
    return None


def takes(*rows: torch.Tensor) -> bool:
    """Whether the kernels take ``rows`` (tensors [N, C], on one device) as their operands."""
    return _rows_problem(rows, rows[0].device) is None


def _check(table: torch.Tensor, order: torch.Tensor, *feats: torch.Tensor) -> None:
    """Raise ValueError unless the kernels take these tensors (the rows as :func:`takes` says, on
    the table's device; an int32 [M, K] table and its int32 [M] order)."""
    if table.dtype != torch.int32 or table.dim() != 2 or not table.is_contiguous():
        raise ValueError(f"mma conv: the table must be a contiguous int32 [M, K], got "
                         f"{table.dtype} {tuple(table.shape)}")
    if order.dtype != torch.int32 or tuple(order.shape) != table.shape[:1] or not order.is_contiguous() \
            or order.device != table.device:
        raise ValueError(f"mma conv: the order must be a contiguous int32 [{table.shape[0]}] on the "
                         f"table's device, got {order.dtype} {tuple(order.shape)} on {order.device}")
    problem = _rows_problem(feats, table.device)
    if problem is not None:
        raise ValueError(problem)


def gather_gemm(src: torch.Tensor, table: torch.Tensor, weight_t: torch.Tensor,
                order: torch.Tensor, bias: torch.Tensor | None = None, relu: bool = False,
                mirror: bool = False) -> torch.Tensor:
    """[M, C_dst] in src's dtype: ``out[m] = sum_k src[table[m, k]] @ weight_t[k].T`` (fp32 sums),
    plus ``bias`` and then a ReLU if given, rounded to src's dtype once; with ``mirror``, offset k
    multiplies ``weight_t[K-1-k]`` instead (a submanifold map's input gradient, no flipped copy).

    src [N, C_src], table int32 [M, K] (entries outside [0, N) are misses), weight_t [K, C_dst,
    C_src] (each offset's weight transposed; contiguous copy made here), order int32 [M]: a
    permutation of the rows, taken in blocks of 128 (a block skips the offsets none of its rows
    has a partner at: ``KernelMap.out_order`` groups rows that share them); bias [C_dst] (or
    [1, C_dst]) in src's dtype, or None."""
    volume, c_dst, c_src = weight_t.shape
    weight_t = weight_t.contiguous()
    _check(table, order, src, weight_t.view(volume * c_dst, c_src))
    if table.shape[1] != volume or src.shape[1] != c_src or c_dst % CHANNEL_MULTIPLE:
        raise ValueError(f"mma conv: table {tuple(table.shape)}, src {tuple(src.shape)} and weight_t "
                         f"{tuple(weight_t.shape)} do not agree")
    if bias is None:
        bias = src.new_empty(0)
    elif bias.numel() != c_dst or bias.dtype != src.dtype or bias.device != src.device:
        raise ValueError(f"mma conv: the bias must hold {c_dst} values of {src.dtype} on "
                         f"{src.device}, got {bias.dtype} {tuple(bias.shape)} on {bias.device}")
    out = src.new_empty(table.shape[0], c_dst)
    row_blocks = -(-table.shape[0] // GEMM_ROWS)
    cols = _gemm_cols(row_blocks, c_dst, src.device)
    grid = (row_blocks, c_dst // cols)
    launch(_gather_gemm_kernel(src.dtype, cols, GEMM_STEP_CHANNELS), grid,
           [src, table, order, weight_t, bias.reshape(-1).contiguous(), int(relu), int(mirror), out],
           src.device, block_dim=THREADS)
    return out


def weight_grad(a: torch.Tensor, b: torch.Tensor, table: torch.Tensor, order: torch.Tensor,
                gather_a: bool, mirror: bool = False) -> torch.Tensor:
    """float32 [K, C_a, C_b]: ``grad[k] = sum_m a_m^T b_m`` over the table's rows m, with
    ``a_m = a[table[m, k]]``, ``b_m = b[m]`` when ``gather_a``, else ``a_m = a[m]``, ``b_m =
    b[table[m, k]]`` (misses: zero rows); with ``mirror`` that sum lands in ``grad[K-1-k]``.
    a [N_a, C_a], b [N_b, C_b], table int32 [M, K]; order as in :func:`gather_gemm` (steps of
    GRAD_STEP_ROWS of its rows without a partner are skipped)."""
    _check(table, order, a, b)
    m_rows, volume = table.shape
    tile_a, tile_b = _tile(a.shape[1]), _tile(b.shape[1])
    tiles = (a.shape[1] // tile_a) * (b.shape[1] // tile_b)
    chunk_rows = _grad_chunk_rows(m_rows, volume * tiles, a.device)
    chunks = max(1, -(-m_rows // chunk_rows))
    partial = torch.empty(chunks, volume, a.shape[1], b.shape[1], dtype=torch.float32, device=a.device)
    launch(_weight_grad_kernel(a.dtype, tile_a, tile_b, GRAD_STEP_ROWS), (chunks, tiles, volume),
           [a, b, table, order, int(gather_a), int(mirror), chunk_rows, partial], a.device,
           block_dim=THREADS)
    return partial.sum(0)

"""Row gathers of the padded and gather layouts (``kernels.sparse.rows``): one submanifold 3x3x3
map's output-side table [N, 27] gathered from [N, C] feats, block by block as the gather layout
does (``functional._GATHER_BLOCK_ELEMENTS`` on the device), per dtype and channel count.

    python -m bench.row_gather [--devices cuda] [--sizes 1e5 1e6] [--channels 64 128] [--repeats 5]

Columns (best of ``--repeats``, ms, and GB/s of gathered bytes written plus read): the Warp kernel
in 64-bit and in 32-bit words, and the peers: the same 64-bit copy launched in 2D (thread (row,
word), as the library launched it until 2026-12-20: Warp unravels the index with 64-bit
divisions), ``index_select`` on the feats with a fill row appended (the library's other way, the
``cat`` included) and a contiguous ``copy_`` of the same bytes (what the memory system gives
without the indexing).
"""
from __future__ import annotations

import argparse

import torch
import warp as wp

import kernels.sparse as sp
from bench.sparse_conv import shell_cloud, timed
from kernels.runtime import launch
from kernels.sparse import functional, rows


@wp.kernel(module="unique", module_options={"enable_backward": False})
def _gather_2d(src: wp.array2d(dtype=wp.int64), index: wp.array(dtype=wp.int32), fill: wp.int64,
               out: wp.array2d(dtype=wp.int64)):
    """The peer: thread (r, w) of a 2D launch copies word w of row r."""
    r, w = wp.tid()
    i = index[r]
    value = fill
    if i < src.shape[0]:
        value = src[i, w]
    out[r, w] = value


def _block_ranges(n: int, block_rows: int):
    """(first, last) row of each block of ``block_rows`` rows of an n-row table."""
    return [(a, min(n, a + block_rows)) for a in range(0, n, block_rows)]


def _gathers(feats: torch.Tensor, table: torch.Tensor, word_types, warp: bool):
    """One pass of the gather layout's own block loop (``functional._gather_blocks``) with the Warp
    kernel (in ``word_types``) or index_select."""
    saved = rows._WORDS, functional.WARP_GATHER_LAYOUTS.get(feats.device.type)
    rows._WORDS = word_types
    functional.WARP_GATHER_LAYOUTS[feats.device.type] = ("gather",) if warp else ()
    try:
        for _ in functional._gather_blocks(feats, table):
            pass
    finally:
        rows._WORDS, functional.WARP_GATHER_LAYOUTS[feats.device.type] = saved


def _gathers_2d(feats: torch.Tensor, table: torch.Tensor, block_rows: int):
    """The same pass in 64-bit words with the 2D-launched peer kernel."""
    k = table.shape[1]
    words = feats.view(torch.int64)
    buf = words.new_empty(min(block_rows, table.shape[0]) * k, words.shape[1])
    for a, b in _block_ranges(table.shape[0], block_rows):
        launch(_gather_2d, ((b - a) * k, words.shape[1]), [words, table[a:b].reshape(-1), 0,
               buf[: (b - a) * k]], feats.device)


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--devices", nargs="+", default=["cuda"] if torch.cuda.is_available() else ["cpu"])
    p.add_argument("--sizes", nargs="+", type=float, default=[1e5, 1e6], help="voxels of the cloud")
    p.add_argument("--channels", nargs="+", type=int, default=[64, 128])
    p.add_argument("--dtypes", nargs="+", choices=("float32", "float16"), default=["float16", "float32"])
    p.add_argument("--repeats", type=int, default=5)
    args = p.parse_args(argv)
    if "cuda" in args.devices and not torch.cuda.is_available():
        p.error("--devices cuda: no CUDA device here")
    for device in map(torch.device, args.devices):
        card = torch.cuda.get_device_name(device) if device.type == "cuda" else "CPU"
        print(f"\n| {card} | voxels | C | dtype | MB gathered | Warp 64-bit | Warp 32-bit | "
              f"Warp 64-bit, 2D launch | index_select | copy_ |\n|---|---|---|---|---|---|---|---|---|---|")
        for size in args.sizes:
            coords = shell_cloud(int(size), torch.Generator().manual_seed(0)).to(device)
            x = sp.SparseTensor(torch.zeros(len(coords), 1, device=device), coords)
            table = x.manager.submanifold_map(x.coord_key, 3).out_table
            n, k = table.shape
            for c in args.channels:
                for dtype in map(lambda name: getattr(torch, name), args.dtypes):
                    feats = torch.randn(n, c, device=device).to(dtype)
                    block_rows = max(1, functional._GATHER_BLOCK_ELEMENTS[device.type] // (k * c))
                    gathered = n * k * c * feats.element_size()
                    src_copy = torch.empty(min(block_rows, n) * k * c, dtype=dtype, device=device)
                    dst_copy = torch.empty_like(src_copy)

                    def copies():  # the same bytes, block by block, contiguously
                        for a, b in _block_ranges(n, block_rows):
                            m = (b - a) * k * c
                            dst_copy[:m].copy_(src_copy[:m])
                    ms = [timed(lambda: _gathers(feats, table, rows._WORDS, True), device, args.repeats),
                          timed(lambda: _gathers(feats, table, rows._WORDS[1:], True), device, args.repeats),
                          timed(lambda: _gathers_2d(feats, table, block_rows), device, args.repeats),
                          timed(lambda: _gathers(feats, table, rows._WORDS, False), device, args.repeats),
                          timed(copies, device, args.repeats)]
                    cells = " | ".join(f"{t:.2f} ({2 * gathered / t / 1e6:.0f})" for t in ms)
                    print(f"| | {n:,} | {c} | {str(dtype)[6:]} | {gathered / 1e6:.0f} | {cells} |")


if __name__ == "__main__":
    main()

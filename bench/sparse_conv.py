"""Time one 3x3x3 submanifold kernels.sparse conv on surface-like clouds, CPU and (if present) GPU.

    python -m bench.sparse_conv [--sizes 1e4 1e5 1e6] [--channels 64 128] [--devices cpu cuda]
                                [--paths pairs padded gather mma tile] [--repeats 5] [--threads N]

Cloud: two 1-voxel-thick sphere shells (one per batch item), ~10 neighbours per voxel in 3x3x3.
Columns: kernel-map build (fresh manager: hash table + lookups + the path's layout), conv forward and
forward+backward given the cached map, fp32, fp16 and (CPU) bf16, for each feature path ("pairs":
one GEMM per offset; "padded": one gather + one GEMM over all 27 offsets, skipped above 2^27
gathered elements; "gather": blocks of output rows gathered through the output-side table, one
GEMM each, and in the backward the mirrored forward and one weight-gradient GEMM each; "mma": the
gather layout's GEMMs on the tensor-core kernels of ``kernels.sparse.mma_conv`` (fp16; "gather" runs
them as a row gather and ``mm``); "tile": one Warp tile
kernel per direction and one for the weight gradient, ``kernels.sparse.tile_conv``; the library
picks by ``functional.PADDED_MAX_ELEMENTS``, ``functional.GATHER_MIN_FILL`` and ``functional.TILE_MIN_FILL``). Peers measured in the same run:
``map/torch`` = kernel map with torch only (sort + searchsorted of the 27 shifted keys);
``fwd/mm`` = forward time over one dense ``mm`` of the same FLOPs ([pairs, C] @ [C, C]), i.e. how
far the gather/scatter is from GEMM-bound.
"""
from __future__ import annotations

import argparse
import itertools
import math

import torch

import kernels.sparse as sp
import kernels.sparse.functional as spf
from bench.timing import times_ms
from kernels.sparse.hashing import pack, unpack

_PADDED_CAP = 1 << 27


def timed(fn, device, repeats):
    """Best of ``repeats`` wall times in ms (the minimum is the robust statistic on a shared box)."""
    return min(times_ms(fn, device, repeats))


def shell_cloud(n: int, generator: torch.Generator) -> torch.Tensor:
    """About ``n`` unique int32 (b, x, y, z) voxels on two sphere shells (batch 0 and 1)."""
    def shell(radius):
        m = int(40 * radius * radius) + 1000
        d = torch.randn(m, 3, generator=generator, dtype=torch.float64)
        pts = torch.floor(d / d.norm(dim=1, keepdim=True) * radius).to(torch.int32)
        rows = torch.cat([torch.zeros(m, 1, dtype=torch.int32), pts], 1)
        return unpack(torch.unique(pack(rows)), 4)[:, 1:]

    radius = math.sqrt(n / 2 / (4 * math.pi * 1.2))
    count = shell(radius).shape[0]
    radius *= math.sqrt(n / 2 / count)
    parts = []
    for b in range(2):
        vox = shell(radius)
        parts.append(torch.cat([torch.full((vox.shape[0], 1), b, dtype=torch.int32), vox], 1))
    return torch.cat(parts)


def torch_kernel_map(coords: torch.Tensor) -> torch.Tensor:
    """Peer: nbr [27, N] with torch only (sorted keys + searchsorted)."""
    keys = pack(coords)
    sorted_keys, order = torch.sort(keys)
    offsets = sp.kernel_offsets(3, 3, 1, coords.device)
    out = []
    for off in offsets:
        shifted = coords.clone()
        shifted[:, 1:] += off
        q = pack(shifted)
        pos = torch.searchsorted(sorted_keys, q).clamp_max(len(keys) - 1)
        out.append(torch.where(sorted_keys[pos] == q, order[pos], -1))
    return torch.stack(out)


def bench_one(coords, channels, device, dtype, path, repeats):
    limit = _PADDED_CAP if path == "padded" else 0
    fill = 0.0 if path in ("gather", "mma") else None
    spf.MMA_GATHER = {"cpu": path == "mma", "cuda": path == "mma"}
    spf.PADDED_MAX_ELEMENTS = {"cpu": (limit, limit), "cuda": (limit, limit)}
    spf.GATHER_MIN_FILL = {"cpu": (fill,) * 3, "cuda": (fill,) * 3}
    tile_fill = 0.0 if path == "tile" else None
    spf.TILE_MIN_FILL = {"cpu": tile_fill, "cuda": tile_fill}
    coords = coords.to(device)
    feats = torch.randn(coords.shape[0], channels, device=device, dtype=dtype)
    conv = sp.Conv3d(channels, channels, 3).to(device)

    def build():
        x = sp.SparseTensor(feats, coords)
        kernel_map = x.manager.submanifold_map(x.coord_key, 3)
        if path == "pairs":
            return kernel_map.pairs
        if path == "tile":
            return kernel_map.tile
        return kernel_map.padded if path == "padded" else kernel_map.out_table

    build()
    pairs = sp.SparseTensor(feats, coords).manager.submanifold_map(0, 3).n_pairs
    x = sp.SparseTensor(feats, coords)
    x.manager.submanifold_map(x.coord_key, 3)
    leaf = feats.clone().requires_grad_(True)

    def fwd():
        with torch.no_grad():
            conv(x)

    def fwd_bwd():
        conv(x.replace(leaf)).feats.float().sum().backward()

    a = torch.randn(pairs, channels, device=device, dtype=dtype)
    w = torch.randn(channels, channels, device=device, dtype=dtype)
    t_mm = timed(lambda: a @ w, device, repeats)
    t_fwd = timed(fwd, device, repeats)
    return {
        "pairs/voxel": pairs / coords.shape[0],
        "map": timed(build, device, repeats),
        "map/torch": timed(lambda: torch_kernel_map(coords), device, repeats) if dtype == torch.float32 else float("nan"),
        "fwd": t_fwd,
        "fwd+bwd": timed(fwd_bwd, device, repeats),
        "fwd/mm": t_fwd / t_mm,
        "GFLOP/s": 2 * pairs * channels * channels / t_fwd / 1e6,
    }


def main():
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--sizes", nargs="+", type=float, default=[1e4, 1e5, 1e6])
    parser.add_argument("--channels", nargs="+", type=int, default=[64, 128])
    parser.add_argument("--devices", nargs="+",
                        default=["cpu", "cuda"] if torch.cuda.is_available() else ["cpu"])
    parser.add_argument("--paths", nargs="+", default=["pairs", "padded"],
                        choices=["pairs", "padded", "gather", "mma", "tile"])
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--threads", type=int, default=None, help="torch CPU threads")
    parser.add_argument("--dtypes", nargs="+", default=["float32", "float16", "bfloat16"],
                        choices=["float32", "float16", "bfloat16"],
                        help="feature dtypes (bfloat16 is timed on CPU only: GPUs use fp16)")
    args = parser.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    gen = torch.Generator().manual_seed(0)
    clouds = {int(n): shell_cloud(int(n), gen) for n in args.sizes}
    header = ["device", "dtype", "path", "voxels", "C", "pairs/voxel", "map", "map/torch", "fwd",
              "fwd+bwd", "fwd/mm", "GFLOP/s"]
    print("times in ms (best of --repeats)")
    print(" | ".join(header))
    for name in args.devices:
        device = torch.device(name)
        label = (torch.cuda.get_device_name(device) if device.type == "cuda"
                 else f"CPU ({torch.get_num_threads()} threads)")
        dtypes = [getattr(torch, name) for name in args.dtypes
                  if not (name == "bfloat16" and device.type == "cuda")]
        for n, coords in clouds.items():
            for channels in args.channels:
                for dtype, path in itertools.product(dtypes, args.paths):
                    if path == "padded" and 27 * coords.shape[0] * channels > _PADDED_CAP:
                        continue
                    r = bench_one(coords, channels, device, dtype, path, args.repeats)
                    cells = [label, str(dtype).replace("torch.", ""), path, str(coords.shape[0]),
                             str(channels)] + [f"{r[h]:.2f}" if h in ("pairs/voxel", "fwd/mm")
                                               else f"{r[h]:.1f}" for h in header[5:]]
                    print(" | ".join(cells), flush=True)


if __name__ == "__main__":
    main()

"""The tensor-core kernels of ``kernels.sparse.mma_conv`` against the gather layout's torch way
(Warp row gather into a buffer, then ``mm``), on one submanifold 3x3x3 map, fp16.

    python -m bench.mma_conv [--sizes 1e5 1e6] [--channels 64 128] [--clouds shell solid] [--repeats 5]

Clouds: ``shell`` (two 1-voxel-thick sphere shells, ~11 of 27 partners a voxel, like the
backbone's maps) and ``solid`` (a solid cube of voxels, nearly every partner there, like the
neck's generated levels). Columns (best of ``--repeats``, ms, and TFLOP/s of the K x M x C x C
multiply-adds of the table, zeros included): the forward (``gather_gemm``, the map's outputs in
``KernelMap.out_order`` and in voxel order, against ``functional._gather_mm`` with the kernels
off) and the weight gradient through the table (``weight_grad`` with the inputs gathered, both
orders, against ``functional._gather_weight_grad``).

``--against FILE`` instead times the kernels against another version of their module, loaded from
FILE in the same process (a kernel change measured side by side on one machine, whose host and
clocks differ from the next one's), e.g. the last commit's::

    git show HEAD:kernels/sparse/mma_conv.py > /tmp/mma_conv_before.py
    python -m bench.mma_conv --against /tmp/mma_conv_before.py

Columns: this version's and the other's forward and weight gradient (rows sorted, best of
``--repeats``, each timed twice, alternating), and whether both give the same bits.
"""
from __future__ import annotations

import argparse
import importlib.util
import pathlib
import sys

import torch

import kernels.sparse as sp
from bench.sparse_conv import shell_cloud, timed
from kernels.sparse import functional, mma_conv


def solid_cloud(n: int) -> torch.Tensor:
    """int32 [~n, 4]: one batch item's solid cube of ~n voxels."""
    side = round(n ** (1 / 3))
    grid = torch.stack(torch.meshgrid(*[torch.arange(side)] * 3, indexing="ij"), -1).reshape(-1, 3)
    return torch.cat([torch.zeros(len(grid), 1, dtype=torch.long), grid], 1).int()


def load_module(path: str):
    """Another version of ``kernels.sparse.mma_conv`` from the file at ``path``, imported inside
    the ``kernels.sparse`` package (its relative imports resolve as the module's own)."""
    name = "kernels.sparse._mma_conv_" + pathlib.Path(path).stem.replace("-", "_")
    spec = importlib.util.spec_from_file_location(name, path)
    if spec is None:
        raise SystemExit(f"--against {path}: not a Python file")
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module
    spec.loader.exec_module(module)
    return module


def _maps(args, device):
    """(cloud name, kernel map) of each cloud and size asked for."""
    for cloud in args.clouds:
        for size in args.sizes:
            coords = (shell_cloud(int(size), torch.Generator().manual_seed(0)) if cloud == "shell"
                      else solid_cloud(int(size))).to(device)
            x = sp.SparseTensor(torch.zeros(len(coords), 1, device=device), coords)
            yield cloud, x.manager.submanifold_map(x.coord_key, 3)


def _against(args, device, other) -> None:
    print(f"\n| {torch.cuda.get_device_name(device)} | cloud | voxels | C | forward, this / other | "
          f"weight grad, this / other | same bits |\n|---|---|---|---|---|---|---|")
    for cloud, kernel_map in _maps(args, device):
        table, order = kernel_map.out_table, kernel_map.out_order
        n, k = table.shape
        for c in args.channels:
            gen = torch.Generator(device=device).manual_seed(0)
            feats = torch.randn(n, c, device=device, generator=gen).half()
            grad_out = torch.randn(n, c, device=device, generator=gen).half()
            w_t = (torch.randn(k, c, c, device=device, generator=gen) / c).half()
            cells, same = [], True
            for run in (lambda m: m.gather_gemm(feats, table, w_t, order),
                        lambda m: m.weight_grad(feats, grad_out, table, order, True)):
                same &= bool(torch.equal(run(mma_conv), run(other)))
                ms = {mma_conv: [], other: []}
                for _ in range(2):
                    for module in ms:
                        ms[module].append(timed(lambda: run(module), device, args.repeats))
                cells.append(f"{min(ms[mma_conv]):.2f} / {min(ms[other]):.2f}")
            print(f"| | {cloud} | {n:,} | {c} | {' | '.join(cells)} | {same} |", flush=True)


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--sizes", nargs="+", type=float, default=[1e5, 1e6], help="voxels of the cloud")
    p.add_argument("--channels", nargs="+", type=int, default=[64, 128])
    p.add_argument("--clouds", nargs="+", choices=("shell", "solid"), default=["shell", "solid"])
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--against", metavar="FILE",
                   help="time the kernels against another version of kernels/sparse/mma_conv.py "
                        "(e.g. from git show REV:kernels/sparse/mma_conv.py) in this process")
    args = p.parse_args(argv)
    if not torch.cuda.is_available():
        p.error("the mma kernels run on CUDA only, and there is no CUDA device here")
    bad = [c for c in args.channels if c % mma_conv.CHANNEL_MULTIPLE]
    if bad:
        p.error(f"--channels {bad}: the kernels take multiples of {mma_conv.CHANNEL_MULTIPLE}")
    device = torch.device("cuda")
    if args.against:
        if not pathlib.Path(args.against).is_file():
            p.error(f"--against {args.against}: no such file")
        _against(args, device, load_module(args.against))
        return
    print(f"\n| {torch.cuda.get_device_name(device)} | cloud | voxels | fill | C | forward mma, rows "
          f"sorted | forward mma, voxel order | forward gather + mm | weight grad mma, sorted | weight "
          f"grad mma, voxel order | weight grad gather + mm |\n|---|---|---|---|---|---|---|---|---|---|---|")
    for cloud, kernel_map in _maps(args, device):
        table = kernel_map.out_table
        n, k = table.shape
        fill = kernel_map.n_pairs / (n * k)
        orders = {"sorted": kernel_map.out_order,
                  "voxel order": torch.arange(n, dtype=torch.int32, device=device)}
        for c in args.channels:
            feats = torch.randn(n, c, device=device).half()
            grad_out = torch.randn(n, c, device=device).half()
            w = (torch.randn(k, c, c, device=device) / c).half()
            w_t = w.transpose(1, 2).contiguous()
            was_on, functional.MMA_GATHER["cuda"] = functional.MMA_GATHER["cuda"], False
            ms = [timed(lambda: mma_conv.gather_gemm(feats, table, w_t, order), device, args.repeats)
                  for order in orders.values()]
            ms.append(timed(lambda: functional._gather_mm(feats, w, kernel_map), device, args.repeats))
            ms += [timed(lambda: mma_conv.weight_grad(feats, grad_out, table, order, True),
                         device, args.repeats) for order in orders.values()]
            ms.append(timed(lambda: functional._gather_weight_grad(feats, grad_out, w, kernel_map),
                            device, args.repeats))
            functional.MMA_GATHER["cuda"] = was_on
            flops = 2 * n * k * c * c
            cells = " | ".join(f"{t:.2f} ({flops / t / 1e9:.0f})" for t in ms)
            print(f"| | {cloud} | {n:,} | {fill:.2f} | {c} | {cells} |", flush=True)


if __name__ == "__main__":
    main()

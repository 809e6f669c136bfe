"""Host time of the inference path's small steps, each against the way it was done before, in the
same process (on a GPU host this time, not the kernels, bounds ``predict``).

    python -m bench.host_overhead [--device cpu|cuda] [--calls 500] [--repeats 5] [--config scannet]

- conv block: one inference Conv3d(8, 8, 3) + BatchNorm + ReLU on 129 voxels through the padded
  layout (what CUDA runs for small maps): ours (``sp.conv_norm(..., relu=True)``: the BatchNorm
  folded into the conv's kernel and bias, added in its GEMM with the ReLU in the GEMM's epilogue;
  no autograd Function without a gradient) against ``sp.conv``'s steps through
  ``_SparseConvFunction.apply`` and ``SparseTensor.replace``, as they ran before (its autocast
  context is now entered only under autocast, so the peer is a little faster than the old code);
- mode check: what ``predict_batch`` does to an eval model (look for a training submodule)
  against switching every module to eval and back (``eval()`` + ``train(False)``);
- GEMM + bias + ReLU, as an inference conv's padded layout ends: ours (``torch._addmm_activation``,
  the ReLU in cuBLASLt's epilogue on CUDA) against ``addmm`` then ``relu_``, on a small map's
  shapes (129 x 216 @ 216 x 8: host time) and on a 1 cm room's largest 128-channel level
  (26,574 x 3456 @ 3456 x 128, CUDA only: device time, since each batch of calls is synchronised).

Reports microseconds per call (best of ``--repeats`` batches of ``--calls``) and the ratio.
"""
from __future__ import annotations

import argparse

import torch

import kernels.sparse as sp
import kernels.sparse.functional as spf
from bench.timing import times_ms
from tun3d.model import TUN3D


def _conv_block_pair(device):
    """(ours, before): one inference conv + BN + ReLU block, both on the padded layout."""
    gen = torch.Generator().manual_seed(0)
    coords = torch.unique((torch.rand(200, 3, generator=gen) * 6).int(), dim=0)
    coords = torch.cat([torch.zeros(len(coords), 1, dtype=torch.int32), coords], 1).to(device)
    x = sp.SparseTensor(torch.randn(len(coords), 8, generator=gen).to(device), coords)
    conv, bn = sp.Conv3d(8, 8, 3).to(device).eval(), sp.BatchNorm(8).to(device).eval()

    def ours():
        return sp.conv_norm(conv, bn, x, relu=True)

    def before():  # sp.conv's steps as they were, through the autograd Function
        spf._check_geometry(3, 1)
        spf._check_weight(x, conv.kernel, 3)
        kmap = x.manager.submanifold_map(x.coord_key, 3)
        feats = x.feats.to(spf.compute_dtype(x.feats))
        layout = spf._layout(kmap, 8, 8, feats.dtype, False)
        out = spf._SparseConvFunction.apply(feats, conv.kernel, kmap, layout)
        y = sp.SparseTensor._derived(out, x.manager, x.coord_key)
        y = y.replace(bn.bn(y.feats))
        return y.replace(torch.relu(y.feats))

    return ours, before


def _gemm_relu_pair(device, rows: int, inner: int, cols: int):
    """(ours, before): ``relu(bias + a @ b)`` with the ReLU in the GEMM's epilogue, or after it."""
    gen = torch.Generator().manual_seed(0)
    a, b, bias = (torch.randn(shape, generator=gen).to(device)
                  for shape in ((rows, inner), (inner, cols), (cols,)))
    return (lambda: torch._addmm_activation(bias, a, b),
            lambda: torch.addmm(bias, a, b).relu_())


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    p.add_argument("--calls", type=int, default=500)
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--config", default="scannet", help="model config of the mode check")
    args = p.parse_args(argv)
    device = torch.device(args.device)
    spf.PADDED_MAX_ELEMENTS = {**spf.PADDED_MAX_ELEMENTS, device.type: spf.PADDED_MAX_ELEMENTS["cuda"]}
    spf.GATHER_MIN_FILL = {**spf.GATHER_MIN_FILL, device.type: (None,) * 3}
    model = TUN3D.from_config(args.config).to(device).eval()
    n_modules = sum(1 for _ in model.modules())
    cases = [("conv block (129 voxels, padded layout)", *_conv_block_pair(device)),
             (f"mode check ({args.config}, {n_modules} modules)",
              lambda: any(m.training for m in model.modules()),
              lambda: (model.eval(), model.train(False))),
             ("GEMM + bias + ReLU, 129 x 216 @ 216 x 8", *_gemm_relu_pair(device, 129, 216, 8))]
    if device.type == "cuda":
        cases.append(("GEMM + bias + ReLU, 26,574 x 3456 @ 3456 x 128",
                      *_gemm_relu_pair(device, 26574, 3456, 128)))
    name = torch.cuda.get_device_name(device) if device.type == "cuda" else f"CPU ({torch.get_num_threads()} threads)"
    print(f"host time per call, {name}, best of {args.repeats} x {args.calls} calls")
    print("| step | ours (us) | before (us) | before / ours |\n|---|---|---|---|")
    with torch.no_grad():
        for label, ours, before in cases:
            best = {ours: float("inf"), before: float("inf")}
            for _ in range(args.repeats):  # alternating batches: a busy core slows both alike
                for fn in (ours, before):
                    batch_ms = times_ms(lambda: [fn() for _ in range(args.calls)], device, 1)[0]
                    best[fn] = min(best[fn], batch_ms * 1e3 / args.calls)
            print(f"| {label} | {best[ours]:.1f} | {best[before]:.1f} | {best[before] / best[ours]:.2f}x |")


if __name__ == "__main__":
    main()

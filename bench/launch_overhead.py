"""Host cost of one Warp kernel launch from torch tensors: ``kernels.runtime.launch`` (tensors as
checked low-level array descriptors) against the plain way, ``wp.launch`` with ``wp.from_torch``
arrays, in the same process.

    python -m bench.launch_overhead [--device cpu|cuda] [--launches 3000] [--repeats 5]

The kernel is the NMS greedy walk on 64 candidates (5 tensor arguments, as a typical launch here);
both ways launch the same kernel on the same tensors. Reports microseconds per launch (best of
``--repeats`` batches of ``--launches``, CUDA synchronised around each batch) and the ratio.
"""
from __future__ import annotations

import argparse

import torch

from bench.timing import times_ms
from kernels.nms import _greedy_walk
from kernels.runtime import launch, warp, warp_device


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    p.add_argument("--launches", type=int, default=3000)
    p.add_argument("--repeats", type=int, default=5)
    args = p.parse_args(argv)
    wp = warp()
    device = torch.device(args.device)
    n = 64
    tensors = [torch.zeros(n, 1, dtype=torch.int64, device=device),
               torch.zeros(n, dtype=torch.int32, device=device),
               torch.full((n,), n, dtype=torch.int32, device=device),
               torch.zeros(1, dtype=torch.int64, device=device),
               torch.zeros(n, dtype=torch.int32, device=device)]
    stream = wp.stream_from_torch(torch.cuda.current_stream(device)) if device.type == "cuda" else None

    def ours():
        for _ in range(args.launches):
            launch(_greedy_walk, n, tensors, device)

    def plain():
        for _ in range(args.launches):
            wp.launch(_greedy_walk, dim=n, inputs=[wp.from_torch(t) for t in tensors],
                      device=warp_device(device), stream=stream)

    card = torch.cuda.get_device_name(device) if device.type == "cuda" else "CPU"
    per_launch = {name: 1e3 * min(times_ms(fn, device, args.repeats)) / args.launches
                  for name, fn in (("ours", ours), ("plain", plain))}
    print(f"{card}: one launch, 5 tensor arguments: kernels.runtime.launch {per_launch['ours']:.1f} us, "
          f"wp.launch + wp.from_torch {per_launch['plain']:.1f} us, "
          f"plain / ours {per_launch['plain'] / per_launch['ours']:.2f}x")


if __name__ == "__main__":
    main()

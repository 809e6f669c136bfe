"""Compile the pipeline's Warp kernels for GPUs ahead of time, on a machine without one.

    python -m tun3d.precompile --cuda-arch 90 [80 89 ...] [--config synthetic_small] [--out DIR]

Warp compiles a kernel module the first time it runs on a device (a few seconds a module, every
module on a fresh machine, so the first ``predict`` on a new GPU machine or container waits for
it). This runs the pipeline once on the CPU (one prediction and one training step of the model on a
small generated room), which creates every kernel variant the pipeline uses (and the CUDA-only
tensor-core conv kernels, for architectures 80 and newer), then compiles each of those modules for
the given CUDA architectures (80 A100, 89 L4 / RTX 40xx, 90 H100 / H200, ...)
with Warp's bundled NVRTC: no GPU, driver or CUDA toolkit needed. The binaries land in Warp's
kernel cache (``WARP_CACHE_PATH`` when set): point a GPU machine's ``WARP_CACHE_PATH`` at a copy
of that folder (e.g. bake it into a container image) and it loads them instead of compiling.
``--out DIR`` writes the files flat into DIR instead (to inspect them; Warp does not load from
there). The CPU binaries are built on the way and stay in the cache too.
"""
from __future__ import annotations

import argparse
import sys
import time

import torch
from tqdm import tqdm

from kernels.runtime import check_cuda_archs, compile_loaded_modules, warp, writable_dir
from tun3d.model import TUN3D
from tun3d.model.configs import CONFIG_NAMES


def run_pipeline_once(config: str, seed: int = 0) -> None:
    """One prediction and one training step (forward + backward) of ``config``'s network on a
    small generated room, on the CPU: creates (and compiles for CPU) the kernels they launch."""
    import kernels.nms, kernels.raycast, kernels.tsdf, kernels.voxelization  # noqa: F401  (their modules)
    from kernels.sparse import mma_conv, pooling, rows
    from tun3d.data.synthetic.generator import generate_scene

    # CUDA's own (fp16 / bf16 training convs, training max pools, union-adds): the CPU run never
    # defines them
    mma_conv.every_kernel()
    pooling.every_kernel()
    rows.every_kernel()

    scene = generate_scene(seed, max_points=4000)
    model = TUN3D.from_config(config)
    with torch.no_grad():
        model.eval().predict(torch.as_tensor(scene["points"]))
    model.train()
    model([scene])["loss"].backward()


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m tun3d.precompile", description=__doc__.splitlines()[0],
        epilog="\n".join(__doc__.splitlines()[2:]), formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--cuda-arch", type=int, nargs="+", required=True, metavar="SM",
                        help="CUDA compute capabilities to compile for, as integers (90 = sm_90)")
    parser.add_argument("--config", default="synthetic_small", choices=CONFIG_NAMES,
                        help="model config whose network runs once (default: the demo model's)")
    parser.add_argument("--out", default=None, metavar="DIR",
                        help="write the files flat into DIR instead of Warp's kernel cache")
    args = parser.parse_args(argv)
    try:  # before the run, not after it
        check_cuda_archs(args.cuda_arch)
    except ValueError as error:
        parser.error(f"--cuda-arch: {error}")
    if args.out is not None and not writable_dir(args.out):
        parser.error(f"--out {args.out}: not a writable folder")

    start = time.perf_counter()
    print(f"running the {args.config} pipeline once on the CPU ...", flush=True)
    run_pipeline_once(args.config)
    with tqdm(desc=f"compiling for sm_{'/'.join(map(str, args.cuda_arch))}", unit="module") as bar:
        def progress(done, total):
            bar.total = total
            bar.update(done - bar.n)
        files = compile_loaded_modules(args.cuda_arch, args.out, progress)
    where = args.out or warp().config.kernel_cache_dir
    print(f"{len(files)} files for {bar.n} modules in {where} ({time.perf_counter() - start:.0f} s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())

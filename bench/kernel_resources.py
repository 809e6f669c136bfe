"""Registers, spills and shared memory of the tensor-core conv kernels (``kernels.sparse.mma_conv``),
each dtype and block shape, from a CUDA toolkit's ``ptxas`` on the PTX Warp's NVRTC makes for them:
no GPU needed.

    python -m bench.kernel_resources [--arch 90]

What a kernel change does to the budget the kernels run in, before a GPU run: ``THREADS`` threads
and two blocks per SM (``launch_bounds``: at most 128 registers a thread), static shared memory at
most 48 KiB a block. ``ptxas`` comes from a CUDA toolkit (``PATH``, ``$CUDA_HOME/bin`` or
``/usr/local/cuda/bin``); where it is older than Warp's NVRTC, the PTX's ``.version`` line is
lowered to the newest it reads (the kernels use no newer PTX), so its counts estimate the GPU
build's. Columns: registers a thread, spill stores / loads (bytes), static and dynamic shared
memory (bytes; the dynamic, Warp's launch size from the module's .meta), and the blocks an SM holds
by registers (64K of them) and by shared memory (228 KiB).
"""
from __future__ import annotations

import argparse
import json
import os
import pathlib
import re
import shutil
import subprocess
import tempfile

from tqdm import tqdm

from kernels.runtime import compile_loaded_modules
from kernels.sparse import mma_conv

SM_REGISTERS = 65536
SM_SHARED_BYTES = 228 * 1024
BLOCK_RESERVED_SHARED_BYTES = 1024  # the driver's share of each block's shared memory


def find_ptxas() -> str | None:
    """The path of a CUDA toolkit's ptxas, or None."""
    found = shutil.which("ptxas")
    if found:
        return found
    for root in (os.environ.get("CUDA_HOME"), "/usr/local/cuda"):
        if root and os.access(os.path.join(root, "bin", "ptxas"), os.X_OK):
            return os.path.join(root, "bin", "ptxas")
    return None


def readable_ptx(ptx: str, newest_version: str | None = None) -> str:
    """``ptx`` as ptxas reads it: NUL bytes (Warp's files end in one) dropped, the ``.version``
    line set to ``newest_version`` where given."""
    ptx = ptx.replace("\0", "")
    if newest_version is not None:
        ptx = re.sub(r"^\.version \S+", f".version {newest_version}", ptx, count=1, flags=re.M)
    return ptx


def parse_usage(report: str) -> dict:
    """ptxas ``-v`` output -> {"registers", "spill_stores", "spill_loads", "shared"} (ints)."""
    usage = re.search(r"Used (\d+) registers.*?(\d+) bytes smem", report)
    spills = re.search(r"(\d+) bytes spill stores, (\d+) bytes spill loads", report)
    if usage is None or spills is None:
        raise ValueError(f"no resource usage in ptxas output:\n{report}")
    return {"registers": int(usage[1]), "spill_stores": int(spills[1]),
            "spill_loads": int(spills[2]), "shared": int(usage[2])}


def blocks_per_sm(usage: dict, dynamic_shared: int = 0, threads: int = mma_conv.THREADS
                  ) -> tuple[int, int]:
    """(blocks an SM holds by its registers, by its shared memory) for one kernel's ``usage``
    and ``dynamic_shared`` bytes a block; registers are allocated per warp in units of 256."""
    per_warp = -(-usage["registers"] * 32 // 256) * 256
    by_registers = SM_REGISTERS // (per_warp * (threads // 32))
    by_shared = SM_SHARED_BYTES // (usage["shared"] + dynamic_shared + BLOCK_RESERVED_SHARED_BYTES)
    return by_registers, by_shared


def dynamic_shared_bytes(meta_path: pathlib.Path) -> int:
    """The dynamic shared memory Warp launches a module's forward kernel with (its .meta file)."""
    if not meta_path.exists():
        return 0
    meta = json.loads(meta_path.read_text())
    return max((v for k, v in meta.items() if k.endswith("forward_smem_bytes")), default=0)


def assemble(ptxas: str, ptx_path: pathlib.Path, arch: int) -> dict:
    """ptxas ``-v`` on one PTX file for sm_``arch``: its :func:`parse_usage`."""
    ptx = ptx_path.read_text(errors="replace")
    version = None
    with tempfile.TemporaryDirectory() as tmp:
        source, cubin = pathlib.Path(tmp, "kernel.ptx"), pathlib.Path(tmp, "kernel.cubin")
        for _ in range(2):  # as it is, then at the newest PTX version this ptxas names
            source.write_text(readable_ptx(ptx, version))
            run = subprocess.run([ptxas, f"-arch=sm_{arch}", "-v", str(source), "-o", str(cubin)],
                                 capture_output=True, text=True)
            if run.returncode == 0:
                return parse_usage(run.stderr + run.stdout)
            older = re.search(r"Unsupported \.version \S+; current version is '([\d.]+)'", run.stderr)
            if older is None or version is not None:
                break
            version = older[1]
    raise RuntimeError(f"ptxas failed on {ptx_path.name}:\n{run.stderr}")


def kernel_label(cu_source: str) -> str:
    """The native block function's name in a kernel's CUDA source (dtype and constants in it)."""
    found = re.search(r"\b((?:gather_gemm|weight_grad)_block_\w+?)\s*\(", cu_source)
    return found[1] if found else "?"


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--arch", type=int, default=90, help="the SM architecture to assemble for (90: H100)")
    args = p.parse_args(argv)
    ptxas = find_ptxas()
    if ptxas is None:
        p.error("no ptxas found (a CUDA toolkit's: on PATH, in $CUDA_HOME/bin or /usr/local/cuda/bin)")
    if args.arch < mma_conv.MIN_CUDA_ARCH:
        p.error(f"--arch {args.arch}: the kernels need sm_{mma_conv.MIN_CUDA_ARCH} or newer")
    kernels = mma_conv.every_kernel()  # defines them (CUDA-only: never launched here)
    with tempfile.TemporaryDirectory() as out, tqdm(desc=f"compiling for sm_{args.arch}", unit="module") as bar:
        def progress(done, total):
            bar.total = total
            bar.update(done - bar.n)
        files = compile_loaded_modules([args.arch], out, progress, kernels)
        rows = []
        for ptx_path in sorted(f for f in map(pathlib.Path, files) if f.suffix == ".ptx"):
            stem = ptx_path.with_name(ptx_path.name.split(".")[0])
            rows.append((kernel_label(stem.with_suffix(".cu").read_text()),
                         assemble(ptxas, ptx_path, args.arch),
                         dynamic_shared_bytes(stem.with_suffix(".meta"))))
    print(f"ptxas: {ptxas}, sm_{args.arch}, {mma_conv.THREADS} threads a block\n")
    print("| kernel | registers | spill stores / loads (bytes) | shared static / dynamic (bytes) | "
          "blocks per SM by registers / shared |\n|---|---|---|---|---|")
    for label, usage, dynamic in sorted(rows):
        by_registers, by_shared = blocks_per_sm(usage, dynamic)
        print(f"| {label} | {usage['registers']} | {usage['spill_stores']} / {usage['spill_loads']} | "
              f"{usage['shared']} / {dynamic} | {by_registers} / {by_shared} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

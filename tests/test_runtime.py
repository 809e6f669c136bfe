"""kernels.runtime: lazy, once-per-process initialisation and argument checks."""
import os
import resource
import subprocess
import sys

import pytest
import torch

from kernels import runtime


def test_warp_uses_the_configured_cache():
    wp = runtime.warp()
    assert runtime.warp() is wp  # initialised once
    assert wp.config.kernel_cache_dir.startswith(os.environ["WARP_CACHE_PATH"])  # + version folder


def test_taichi_initialises_once_and_keeps_a_users_runtime():
    ti = runtime.taichi("cpu")
    prog = ti.lang.impl.get_runtime().prog
    assert prog is not None
    expected = ti.cuda if torch.cuda.is_available() else ti.x64
    assert ti.lang.impl.current_cfg().arch == expected
    runtime.taichi("cpu")
    assert ti.lang.impl.get_runtime().prog is prog  # not re-initialised


def test_warp_device_names():
    assert runtime.warp_device("cpu") == "cpu"
    assert runtime.warp_device(torch.device("cuda", 1)) == "cuda:1"
    with pytest.raises(ValueError, match="meta"):
        runtime.warp_device("meta")


def test_argument_checks_name_the_argument():
    with pytest.raises(TypeError, match="points"):
        runtime.check_tensor("points", [1, 2, 3])
    with pytest.raises(ValueError, match="points"):
        runtime.check_tensor("points", torch.zeros(2, 2), last_dim=3)
    with pytest.raises(ValueError, match="NaN"):
        runtime.check_tensor("points", torch.tensor([float("nan")]), finite=True)
    with pytest.raises(ValueError, match="voxel_size"):
        runtime.check_positive("voxel_size", -1)
    with pytest.raises(TypeError, match="voxel_size"):
        runtime.check_positive("voxel_size", "big")



def test_warp_kernels_compile_for_cuda(tmp_path):
    """Every module of ``kernels`` with Warp kernels compiles to PTX for sm_90 (H100/H200) with
    Warp's bundled NVRTC, also on a machine without a GPU: CUDA-only compile errors show up in
    CPU-only CI."""
    import importlib
    import pkgutil

    import kernels
    from warp._src import context

    wp = runtime.warp()
    if context.runtime.toolkit_version is None:
        pytest.skip("this Warp build has no NVRTC")
    names = [m.name for m in pkgutil.walk_packages(kernels.__path__, "kernels.")]
    modules = [importlib.import_module(name) for name in names]
    with_kernels = [m for m in modules if any(isinstance(v, wp.Kernel) for v in vars(m).values())]
    assert {m.__name__ for m in with_kernels} >= {"kernels.nms", "kernels.sparse.hashing",
                                                  "kernels.tsdf", "kernels.voxelization"}
    for module in with_kernels:
        (ptx,) = wp.compile_aot_module(module, arch=90, module_dir=tmp_path / module.__name__,
                                       use_ptx=True)
        assert ptx.suffix == ".ptx" and ".entry" in ptx.read_text(), module.__name__


def test_launch_checks_tensor_dtype_and_ndim_against_the_kernel():
    """Tensors travel as Warp's unchecked array descriptors, so launch checks them itself: a
    mismatch would otherwise reinterpret the bytes silently."""
    from kernels.nms import _greedy_walk
    n = 4
    mask = torch.zeros(n, 1, dtype=torch.int64)
    first_word, group_end = torch.zeros(n, dtype=torch.int32), torch.full((n,), n, dtype=torch.int32)
    removed, kept = torch.zeros(1, dtype=torch.int64), torch.zeros(n, dtype=torch.int32)
    runtime.launch(_greedy_walk, n, [mask, first_word, group_end, removed, kept], "cpu")
    assert kept.tolist() == [1, 1, 1, 1]  # nothing suppresses anything
    with pytest.raises(TypeError, match="argument 'kept' is 1D int32, got a 1D torch.float32 tensor"):
        runtime.launch(_greedy_walk, n, [mask, first_word, group_end, removed, kept.float()], "cpu")
    with pytest.raises(TypeError, match="argument 'mask' is 2D int64, got a 1D torch.int64 tensor"):
        runtime.launch(_greedy_walk, n, [removed, first_word, group_end, removed, kept], "cpu")
    with pytest.raises(TypeError, match="takes 5 arguments, got 4"):
        runtime.launch(_greedy_walk, n, [mask, first_word, group_end, removed], "cpu")
    with pytest.raises(ValueError, match="argument 'kept' is on meta, the launch on cpu"):
        runtime.launch(_greedy_walk, n, [mask, first_word, group_end, removed, kept.to("meta")], "cpu")
    if torch.cuda.is_available():
        with pytest.raises(ValueError, match="argument 'kept' is on cpu, the launch on cuda"):
            runtime.launch(_greedy_walk, n, [t.cuda() for t in (mask, first_word, group_end, removed)]
                           + [kept], "cuda")
    # a refused replay may have packed the arguments before the bad one: the next launch packs
    # all of its own
    assert _walk(6, [(0, 1), (2, 5)], "cpu").tolist() == [1, 0, 1, 1, 1, 0]


def _walk(n: int, suppress: list[tuple[int, int]], device) -> torch.Tensor:
    """kept flags of the NMS greedy walk over n candidates where each (i, j) in ``suppress`` has
    candidate i suppress candidate j (one mask word per row: n <= 64)."""
    from kernels.nms import _greedy_walk
    mask = torch.zeros(n, 1, dtype=torch.int64)
    for i, j in suppress:
        mask[i, 0] |= 1 << j
    kept = torch.zeros(n, dtype=torch.int32, device=device)
    runtime.launch(_greedy_walk, n, [mask.to(device), torch.zeros(n, dtype=torch.int32, device=device),
                                     torch.full((n,), n, dtype=torch.int32, device=device),
                                     torch.zeros(1, dtype=torch.int64, device=device), kept], device)
    return kept.cpu()


def test_launch_replays_the_recorded_command_with_new_arguments(device):
    """Later launches of a kernel replay its first (recorded) launch with their own tensors,
    dimensions and scalars, also from another thread; a launch of no threads does nothing."""
    import threading

    from kernels.nms import _box_extent, _suppression_mask
    assert _walk(4, [], device).tolist() == [1, 1, 1, 1]
    assert _walk(6, [(0, 1), (2, 5)], device).tolist() == [1, 0, 1, 1, 1, 0]
    assert _walk(0, [], device).tolist() == []
    assert _walk(3, [(1, 2)], device).tolist() == [1, 1, 0]
    results = []
    thread = threading.Thread(target=lambda: results.append(_walk(5, [(0, 4)], device).tolist()))
    thread.start()
    thread.join()
    assert results == [[1, 1, 1, 1, 0]]
    # scalars: the same two boxes (IoU 1/3) under an IoU threshold of 0.5, then 0.2
    boxes = torch.tensor([[0.0, 0, 0, 2, 1, 1], [1.0, 0, 0, 2, 1, 1]], device=device)
    extent = _box_extent(boxes, use_z=True)
    ends = torch.full((2,), 2, dtype=torch.int32, device=device)
    first_word = torch.zeros(2, dtype=torch.int32, device=device)
    for threshold, bits in ((0.5, [0, 0]), (0.2, [2, 0])):
        mask = torch.zeros(2, 1, dtype=torch.int64, device=device)
        runtime.launch(_suppression_mask, (2, 1), [extent, 0, threshold, first_word, ends, mask], device)
        assert mask[:, 0].tolist() == bits, threshold


def test_first_launches_from_two_threads_take_turns(monkeypatch):
    """Warp loads a kernel's module on its first launch, without a lock: first launches (and
    generic ones) from several threads run one at a time, and each gives its result."""
    import threading
    import time

    wp = runtime.warp()
    inside, most = [0], [0]
    warp_launch = wp.launch

    def counting(*args, **kwargs):
        inside[0] += 1
        most[0] = max(most[0], inside[0])
        time.sleep(0.05)  # time for another thread to come in, were it let
        try:
            return warp_launch(*args, **kwargs)
        finally:
            inside[0] -= 1

    monkeypatch.setattr(wp, "launch", counting)
    results = []

    def first_walk():  # a thread's first launch of the kernel records it (runtime._recorded)
        results.append(_walk(5, [(0, 4)], "cpu").tolist())

    threads = [threading.Thread(target=first_walk) for _ in range(3)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert results == [[1, 1, 1, 1, 0]] * 3 and most[0] == 1


def test_launch_views_strided_tensors_and_replays_equal_dimensions_with_new_tensors(device):
    """Each replay writes its tensors' pointers, shapes and byte strides into the command (a
    strided view, a contiguous copy, another strided view), also when the dimensions repeat."""
    from kernels.sparse.rows import _gather_kernel
    gather = _gather_kernel(runtime.warp().int32, 2)
    base = torch.arange(40, dtype=torch.int32, device=device).view(10, 4)
    index = torch.tensor([3, 0, 9, 10], dtype=torch.int32, device=device)  # 10: no such row
    for src in (base[:, ::2], base[:, 1::2].contiguous(), base[:, 1::2]):
        out = torch.empty(4, 2, dtype=torch.int32, device=device)
        runtime.launch(gather, 8, [src, index, -1, out], device)
        expected = torch.cat([src.cpu(), torch.full((1, 2), -1, dtype=torch.int32)])[index.long().cpu()]
        assert torch.equal(out.cpu(), expected)


_FAULTS_PER_PASS = """
import resource, sys, torch
from kernels import runtime
if sys.argv[1] == "retain":
    assert runtime.retain_freed_memory()
faults = []
for _ in range(8):  # a forward's pattern: tensors of several sizes written, then all freed
    before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
    tensors = [torch.empty(mib << 18).fill_(1.0) for mib in (24, 8, 40, 16)]
    del tensors
    faults.append(resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before)
print(*faults)
"""


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc's malloc")
def test_retained_freed_memory_serves_later_tensors_without_page_faults():
    # by default glibc hands large freed blocks back to the OS, and later passes fault pages in
    # again (fewer as its dynamic threshold rises); after retain_freed_memory() the memory freed
    # by earlier passes serves the later ones: from the fourth or fifth pass on most passes fault
    # nothing, though the heap may still grow once more later (a small allocation of the
    # interpreter's between two freed blocks: once, in a CI run, the sixth pass faulted the 16 MiB
    # tensor in again)
    counts = {}
    for mode in ("default", "retain"):
        proc = subprocess.run([sys.executable, "-c", _FAULTS_PER_PASS, mode], capture_output=True,
                              text=True, check=True)
        counts[mode] = [int(v) for v in proc.stdout.split()]
    page = resource.getpagesize()
    assert sum(counts["default"][3:]) > (40 << 20) // page, counts
    later = counts["retain"][3:]
    assert sum(f < (88 << 20) // page // 100 for f in later) >= 2, counts
    assert 4 * sum(later) < sum(counts["default"][3:]), counts

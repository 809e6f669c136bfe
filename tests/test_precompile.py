"""Ahead-of-time CUDA compilation without a GPU (``python -m tun3d.precompile``,
``kernels.runtime.compile_loaded_modules``)."""
import os
import subprocess
import sys

import pytest

from kernels.runtime import warp

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def test_precompile_writes_cubin_and_ptx_of_the_pipelines_modules(tmp_path):
    # a fresh process: this one holds every kernel variant the other tests created
    run = subprocess.run([sys.executable, "-m", "tun3d.precompile", "--cuda-arch", "90", "--out", str(tmp_path)],
                         cwd=ROOT, capture_output=True, text=True, timeout=600)
    assert run.returncode == 0, run.stderr[-2000:]
    assert "files for" in run.stdout
    files = os.listdir(tmp_path)
    for name in ("kernels.nms", "kernels.voxelization", "kernels.sparse.hashing", "kernels.sparse.kmap",
                 "kernels.tsdf"):
        cubins = [f for f in files if f.startswith(f"wp_{name}_") and f.endswith(".sm90.cubin")]
        ptxs = [f for f in files if f.startswith(f"wp_{name}_") and f.endswith(".sm75.ptx")]
        assert len(cubins) == 1 and len(ptxs) == 1, (name, files)
        assert (tmp_path / cubins[0]).read_bytes()[:4] == b"\x7fELF"
        assert ".target sm_75" in (tmp_path / ptxs[0]).read_text()
    # the CUDA-only tensor-core kernels (mma.sync: PTX for sm_80 at least), each dtype and block shape
    for kernel in ("gather_gemm", "weight_grad"):
        prefix = f"wp__{kernel}_kernel__locals__{kernel}_"
        cubins = [f for f in files if f.startswith(prefix) and f.endswith(".sm90.cubin")]
        ptxs = [f for f in files if f.startswith(prefix) and f.endswith(".sm80.ptx")]
        assert len(cubins) == len(ptxs) == (4 if kernel == "gather_gemm" else 8), (kernel, files)
        assert not [f for f in files if f.startswith(prefix) and f.endswith(".sm75.ptx")]
    # the name a CUDA launch looks up (the module's default block size) for a module without
    # generic kernels, whose contents do not depend on what ran before
    from warp._src import context
    import kernels.nms  # noqa: F401
    warp()
    assert f"{context.user_modules['kernels.nms'].get_module_identifier()}.sm90.cubin" in files


@pytest.mark.parametrize("argv, message", [
    (["--cuda-arch", "70"], "--cuda-arch: Warp's NVRTC cannot compile for sm_70; it takes 75, "),
    (["--cuda-arch", "90", "999"], "--cuda-arch: Warp's NVRTC cannot compile for sm_999"),
    (["--cuda-arch", "90", "--out", "{file}/sub"], "not a writable folder"),
])
def test_precompile_refuses_what_it_cannot_do_before_running(argv, message, tmp_path, capsys):
    from tun3d.precompile import main
    (tmp_path / "file").write_text("")
    with pytest.raises(SystemExit) as exit_info:
        main([a.format(file=tmp_path / "file") for a in argv])
    assert exit_info.value.code == 2
    assert message in capsys.readouterr().err


def test_compile_loaded_modules_refuses_unsupported_architectures():
    from kernels.runtime import compile_loaded_modules, supported_cuda_archs
    assert 90 in supported_cuda_archs() and 70 not in supported_cuda_archs()
    with pytest.raises(ValueError, match="sm_70"):
        compile_loaded_modules([90, 70])


def test_compile_loaded_modules_compiles_only_the_given_kernels_modules(tmp_path):
    from kernels import nms  # noqa: F401  (more modules loaded than the one asked for)
    from kernels.runtime import compile_loaded_modules
    from kernels.sparse import kmap
    files = compile_loaded_modules([90], tmp_path, kernels=[kmap._offset_keys])
    names = {f.name for f in files}
    assert names and all(name.startswith("wp_kernels.sparse.kmap_") for name in names)
    assert {name.rsplit(".", 1)[1] for name in names} == {"cubin", "ptx"}

"""kernels.runtime: lazy, once-per-process initialisation and argument checks."""
import os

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

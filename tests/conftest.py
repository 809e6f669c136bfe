import os
import tempfile

import pytest
import torch

# Warp's kernel cache must be writable; tests keep it in one place per machine so CI compiles once.
os.environ.setdefault("WARP_CACHE_PATH", os.path.join(tempfile.gettempdir(), "tun3d-warp-cache"))

SHARED_DATA = os.path.join(os.path.dirname(__file__), "..", "..", "shared", "data")


def _devices():
    return [
        pytest.param("cpu", id="cpu"),
        pytest.param("cuda", id="cuda", marks=[
            pytest.mark.gpu,
            pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device")]),
    ]


@pytest.fixture(params=_devices())
def device(request):
    """Runs a test once on CPU and, with `pytest -m gpu` on a GPU machine, once on CUDA."""
    return torch.device(request.param)


@pytest.fixture
def shared_data():
    """Path of ../shared/data (real samples, never copied into the repo); skips when absent."""
    path = os.path.abspath(SHARED_DATA)
    if not os.path.isdir(path):
        pytest.skip("../shared/data is not present")
    return path

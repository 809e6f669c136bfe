import contextlib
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
def no_device_waits(device):
    """A context manager factory: on CUDA, a wait of the host for the device inside the block
    raises (torch's sync debug mode); on CPU the block runs as it is."""
    @contextlib.contextmanager
    def guard():
        if device.type != "cuda":
            yield
            return
        torch.cuda.set_sync_debug_mode("error")
        try:
            yield
        finally:
            torch.cuda.set_sync_debug_mode("default")
    return guard


@pytest.fixture
def shared_data():
    """Path of ../shared/data (real samples, never copied into the repo); skips when absent."""
    path = os.path.abspath(SHARED_DATA)
    if not os.path.isdir(path):
        pytest.skip("../shared/data is not present")
    return path


@pytest.fixture(scope="module")
def one_thread():
    """One torch intra-op thread for the module: many tiny ops (sparse convs on small scenes,
    alignment steps) run several times faster than with two threads on a 2-core box."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


@pytest.fixture(scope="module")
def tiny_model_path(tmp_path_factory):
    """A random synthetic_small checkpoint keeping the top 3 detection locations (a random head
    scores every class ~0.01, just over the threshold) and every wall candidate, so that every
    output file has boxes and walls."""
    from tun3d.model import TUN3D
    from tun3d.model.configs import InferenceConfig
    path = tmp_path_factory.mktemp("model") / "m.safetensors"
    TUN3D.from_config("synthetic_small", test=InferenceConfig(nms_pre=3, score_thr_layout=0.0,
                                                               nms_pre_layout=20)).save(path)
    return str(path)

import contextlib
import os
import tempfile

import pytest
import torch
from torch.utils._python_dispatch import TorchDispatchMode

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


# ops that on CUDA make the host wait for the device: a value read (``item``, ``bool``, ``int``), or
# an output whose size depends on the data
_WAITING_OPS = {"_local_scalar_dense", "nonzero", "masked_select", "_unique2", "unique_dim",
                "unique_consecutive", "bincount"}


class _RaiseOnWaitingOps(TorchDispatchMode):
    """On CPU, raises at each torch op that would wait for the device on CUDA (``_WAITING_OPS``, a
    boolean-mask index, ``repeat_interleave`` without ``output_size``). Host-to-device copies of
    pageable memory and CUDA-only waits inside torch's own formulas (``prod``'s backward looks for
    zeros on the host) have no CPU counterpart: the CUDA run catches those."""

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        kwargs = kwargs or {}
        name = func.overloadpacket.__name__
        bool_index = name in ("index", "index_put", "index_put_") and any(
            isinstance(t, torch.Tensor) and t.dtype == torch.bool for t in args[1] if t is not None)
        unsized = name == "repeat_interleave" and kwargs.get("output_size") is None and (
            isinstance(args[0], torch.Tensor) and (len(args) == 1 or isinstance(args[1], torch.Tensor)))
        if name in _WAITING_OPS or bool_index or unsized:
            raise RuntimeError(f"{func} would wait for the device on CUDA")
        return func(*args, **kwargs)


@pytest.fixture
def no_device_waits(device):
    """A context manager factory: a wait of the host for the device inside the block raises. On
    CUDA torch's sync debug mode catches it; on CPU the ops that would wait on CUDA raise
    (:class:`_RaiseOnWaitingOps`)."""
    @contextlib.contextmanager
    def guard():
        if device.type != "cuda":
            with _RaiseOnWaitingOps():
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

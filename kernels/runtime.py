"""Backend choice and torch <-> Warp / Taichi hand-off, shared by every kernel.

Rules (see DESIGN.md):
- the backend follows the input tensor's device: a CUDA tensor runs on CUDA, a CPU tensor on CPU;
  nothing is moved to another device behind the caller's back;
- Warp and Taichi are initialised lazily, once per process, and never re-initialised when the user
  already started them (a second ``ti.init`` would destroy the user's fields);
- Warp's kernel cache lives in a writable place: ``WARP_CACHE_PATH`` when set, else Warp's default
  when writable, else a per-user folder under the system temp directory.
"""
from __future__ import annotations

import ctypes
import functools
import os
import struct
import tempfile
import threading
import warnings
from pathlib import Path
from typing import Callable, Iterable, Sequence

import numpy as np
import torch

__all__ = [
    "warp", "taichi", "cuda_index", "warp_device", "launch", "compile_loaded_modules",
    "require_cuda_arch", "supported_cuda_archs", "check_cuda_archs",
    "writable_dir", "retain_freed_memory",
    "check_tensor", "check_finite", "check_same_device", "check_positive", "small_matrix",
]

_warp_module = None
_cuda_stream_cache: dict = {}


def writable_dir(path: str | os.PathLike) -> bool:
    """Whether ``path`` is (or can be made) a folder this process can write into."""
    try:
        os.makedirs(path, exist_ok=True)
        probe = os.path.join(path, ".write-probe")
        with open(probe, "w"):
            pass
        os.remove(probe)
        return True
    except OSError:
        return False


def warp():
    """The ``warp`` module, initialised once (quiet banner, writable kernel cache)."""
    global _warp_module
    if _warp_module is not None:
        return _warp_module
    import warp as wp
    from warp._src import context as _wp_context

    if getattr(_wp_context, "runtime", None) is None:  # the user has not called wp.init() yet
        cache = os.environ.get("WARP_CACHE_PATH")
        if not cache:
            default = wp.config.kernel_cache_dir or os.path.join(
                os.path.expanduser("~"), ".cache", "warp")
            if not writable_dir(default):
                default = os.path.join(tempfile.gettempdir(), f"warp-cache-{os.getuid()}")
            cache = default
        wp.config.kernel_cache_dir = cache
        wp.config.log_level = wp.LOG_WARNING
        wp.init()
    _warp_module = wp
    return wp


def taichi(device: torch.device | str | None = None):
    """The ``taichi`` module, initialised once if the user has not done so.

    The arch is ``ti.cuda`` when CUDA is available (CPU tensors are then copied by taichi, which
    works but costs a copy), else ``ti.cpu``; never ``ti.gpu``, which crashes without a GPU.
    """
    import taichi as ti

    if ti.lang.impl.get_runtime().prog is None:
        wants_cuda = torch.cuda.is_available() and (
            device is None or torch.device(device).type == "cuda")
        ti.init(arch=ti.cuda if wants_cuda else ti.cpu, log_level=ti.WARN,
                offline_cache=True, default_ip=ti.i32, default_fp=ti.f32)
    return ti


def cuda_index(device: torch.device) -> int:
    """The index of CUDA ``device`` (the current device where it names none)."""
    return torch.cuda.current_device() if device.index is None else device.index


def warp_device(device: torch.device | str) -> str:
    """Warp's name for a torch device: ``"cpu"`` or ``"cuda:N"``."""
    device = torch.device(device)
    if device.type == "cuda":
        return f"cuda:{cuda_index(device)}"
    if device.type == "cpu":
        return "cpu"
    raise ValueError(f"unsupported device {device}: kernels run on 'cpu' or 'cuda'")


_kernel_params: dict = {}  # kernel -> per argument: (name, Warp dtype, ndim) of an array, else None
_warp_dtypes: dict = {}  # torch dtype -> Warp dtype


def _array_params(kernel) -> list:
    params = _kernel_params.get(kernel)
    if params is None:
        wp = warp()
        params = [(arg.label, arg.type.dtype, arg.type.ndim) if wp.types.is_array(arg.type) else None
                  for arg in kernel.adj.args]
        _kernel_params[kernel] = params
    return params


@functools.cache
def _array_t():
    """Warp's low-level array descriptor type (internal to Warp; what ``wp.from_torch`` builds)."""
    warp()
    from warp._src.types import array_t
    return array_t


# Warp's array_t (warp._src.types): data and grad pointers, shape[4] and byte strides[4] (int32),
# ndim and flags (uint16); packed into an existing descriptor in one call, per ndim (the unused
# dimensions written as zero pad bytes)
_ARRAY_T_LAYOUTS = tuple(struct.Struct(f"=QQ{n}i{4 * (4 - n)}x{n}i{4 * (4 - n)}xHH") for n in range(5))


def _check_array(kernel, param, tensor: torch.Tensor, device: torch.device, device_index: int | None):
    """The device, dtype and ndim checks Warp does not do for low-level descriptors (ValueError,
    TypeError naming the argument). ``device_index``: -1 for a CPU launch, else the CUDA
    device's index (None: any)."""
    if not (tensor.is_cpu if device_index == -1
            else tensor.is_cuda and device_index in (None, tensor.get_device())):
        name = "" if param is None else f" '{param[0]}'"
        raise ValueError(f"kernel {kernel.key}: argument{name} is on {tensor.device}, the launch on "
                         f"{device}")
    dtype = _warp_dtypes.get(tensor.dtype)
    if dtype is None:
        dtype = _warp_dtypes[tensor.dtype] = warp().dtype_from_torch(tensor.dtype)
    if param is None or param[1] is not dtype or param[2] != tensor.dim():
        name = "" if param is None else f" '{param[0]}'"
        expected = "not an array" if param is None else f"{param[2]}D {param[1].__name__}"
        raise TypeError(f"kernel {kernel.key}: argument{name} is {expected}, got a {tensor.dim()}D "
                        f"{tensor.dtype} tensor")


def _new_descriptor(tensor: torch.Tensor):
    """A fresh Warp ``array_t`` viewing ``tensor`` (see :func:`_pack_descriptor`)."""
    descriptor = _array_t()()
    _pack_descriptor(tensor, descriptor)
    return descriptor


def _pack_descriptor(tensor: torch.Tensor, into) -> None:
    """Write a torch tensor's view into Warp's low-level array descriptor ``into`` (an
    ``array_t``; zero-copy, ~2x cheaper to launch with than a ``wp.array``): data pointer, shape,
    byte strides, no gradient. The parameter is a scalar array of the tensor's dtype (checked by
    :func:`_check_array`), the one case ``wp.from_torch`` would handle here. It holds no reference
    to the tensor: the caller keeps the tensor alive while a launch uses it."""
    shape, itemsize = tensor.shape, tensor.element_size()
    _ARRAY_T_LAYOUTS[len(shape)].pack_into(into, 0, tensor.data_ptr(), 0, *shape,
                                           *[st * itemsize for st in tensor.stride()], len(shape), 0)


def _stream_for(device: torch.device):
    """The Warp stream wrapping torch's current stream on ``device`` (None on CPU), one wrapper per
    raw stream. The raw handle is read without building a ``torch.cuda.Stream`` (~4 us a launch)."""
    if device.type != "cuda":
        return None
    index = cuda_index(device)
    key = (index, torch._C._cuda_getCurrentRawStream(index))
    stream = _cuda_stream_cache.get(key)
    if stream is None:
        stream = warp().stream_from_torch(torch.cuda.current_stream(index))
        _cuda_stream_cache[key] = stream
    return stream


def _in_place_scalars(kernel, cmd) -> tuple:
    """Per kernel argument of a recorded launch ``cmd``: whether a later value is written into the
    command's own ctypes scalar (``.value``: what Warp's ``pack_arg`` builds afresh, ~1.5 us, with
    the same conversion) rather than through ``set_param_at_index``; not for arrays, vectors,
    structs, or 16-bit floats (Warp packs their bits)."""
    wp = warp()
    halves = (wp.float16, getattr(wp, "bfloat16", wp.float16))
    return tuple(isinstance(cmd.params[i + 1], ctypes._SimpleCData) and arg.type not in halves
                 for i, arg in enumerate(kernel.adj.args))


# per thread: (kernel, device, block_dim) -> the recorded ``wp.Launch`` that later launches of
# the kernel replay with new arguments and dimensions (skips wp.launch's argument packing)
_recorded = threading.local()
# held over every ``wp.launch`` (a kernel's first launch per thread, and each generic one): Warp
# loads a kernel's module on its first launch without a lock of its own, and two threads must not
# load modules at once (e.g. a training step and the next batch's prepare, training.run)
_loading = threading.Lock()


def launch(kernel, dim, inputs: Sequence, device: torch.device | str,
           block_dim: int | None = None) -> None:
    """Launch a Warp kernel on torch's current stream of ``device``.

    ``inputs`` may mix torch tensors (viewed zero-copy with their natural Warp dtype, which must be
    the parameter's dtype and ndim: checked), Warp arrays and scalars. Tensors go to non-generic
    kernels as Warp's low-level array descriptors, to generic ones as ``wp.array`` views. With
    ``block_dim``, a tiled launch: ``dim`` blocks of ``block_dim`` threads (one thread on CPU).
    A non-generic kernel's first launch on a device is recorded (``record_cmd``) and later ones
    replay it with their own arguments (tensors written into the command's own descriptors, plain
    int and float scalars into its own ctypes values) and dimensions (reset only where they changed).
    """
    wp = warp()
    if not isinstance(device, torch.device):
        device = torch.device(device)
    params = _array_params(kernel)
    if len(inputs) != len(params):
        raise TypeError(f"kernel {kernel.key} takes {len(params)} arguments, got {len(inputs)}")
    stream = _stream_for(device)
    if kernel.is_generic:  # Warp picks the overload from wp.array arguments (and checks them)
        args = [wp.from_torch(a.detach(), requires_grad=False) if isinstance(a, torch.Tensor) else a
                for a in inputs]
        _launch_now(kernel, dim, args, device, stream, block_dim, record=False)
        return
    dims = (dim,) if isinstance(dim, int) else tuple(dim)
    if 0 in dims:
        return  # nothing to run (wp.launch returns without a launch, or a command, here)
    device_index = -1 if device.type == "cpu" else device.index
    cache = getattr(_recorded, "launches", None)
    if cache is None:
        cache = _recorded.launches = {}
    key = (kernel, device, block_dim)
    recorded = cache.get(key)
    if recorded is None:
        for param, a in zip(params, inputs):
            if isinstance(a, torch.Tensor):
                _check_array(kernel, param, a, device, device_index)
        args = [_new_descriptor(a) if isinstance(a, torch.Tensor) else a for a in inputs]
        cmd = _launch_now(kernel, dim, args, device, stream, block_dim, record=True)
        cmd.fwd_args = None  # kept by Warp for its CPU graph capture only; would pin the arguments
        if not all(isinstance(cmd.params[i + 1], _array_t())
                   for i, a in enumerate(inputs) if isinstance(a, torch.Tensor)):
            raise RuntimeError(f"this Warp ({wp.__version__}) lays out a recorded launch's "
                               "parameters differently from the 1.19 series kernels.runtime is "
                               "written for")
        cache[key] = [cmd, dims, _in_place_scalars(kernel, cmd)]
    else:
        cmd, last_dims, in_place = recorded
        if dims != last_dims:
            cmd.set_dim(list(dims) if block_dim is None else list(dims) + [cmd.block_dim])
            recorded[1] = dims
        descriptors = cmd.params  # [0]: the launch bounds, then one per kernel argument
        for i, a in enumerate(inputs):
            if isinstance(a, torch.Tensor):  # checked, then into the command's own descriptor
                _check_array(kernel, params[i], a, device, device_index)
                _pack_descriptor(a, descriptors[i + 1])
            elif in_place[i] and isinstance(a, (int, float)):
                descriptors[i + 1].value = a
            else:  # Warp arrays, vectors, 16-bit floats: Warp converts and checks them
                cmd.set_param_at_index(i, a)
    cmd.launch(stream)


def _launch_now(kernel, dim, args, device, stream, block_dim, record: bool):
    """``wp.launch`` (``wp.launch_tiled`` with ``block_dim``), one thread at a time (``_loading``);
    with ``record``, the recorded ``wp.Launch`` instead of a launch."""
    wp = warp()
    with _loading:
        if block_dim is None:
            return wp.launch(kernel, dim=dim, inputs=args, device=warp_device(device),
                             stream=stream, record_cmd=record)
        return wp.launch_tiled(kernel, dim=dim, inputs=args, device=warp_device(device),
                               stream=stream, block_dim=block_dim, record_cmd=record)


def supported_cuda_archs() -> list[int]:
    """The CUDA architectures (compute capability x 10) Warp's bundled NVRTC compiles for."""
    warp()
    from warp._src import context as _wp_context
    return sorted(_wp_context.runtime.nvrtc_supported_archs)


def check_cuda_archs(cuda_archs: Iterable[int]) -> list[int]:
    """The architectures as ints; ValueError naming the first one Warp's NVRTC cannot build."""
    cuda_archs = [int(a) for a in cuda_archs]
    supported = supported_cuda_archs()
    for arch in cuda_archs:
        if arch not in supported:
            raise ValueError(f"Warp's NVRTC cannot compile for sm_{arch}; it takes "
                             f"{', '.join(map(str, supported))}")
    return cuda_archs


# Warp module name -> the oldest CUDA architecture its kernels compile for (above Warp's own)
_MODULE_MIN_ARCH: dict[str, int] = {}


def require_cuda_arch(kernel, arch: int):
    """Record that ``kernel``'s module needs CUDA architecture ``arch`` (compute capability x 10)
    or newer, for :func:`compile_loaded_modules`; returns the kernel."""
    _MODULE_MIN_ARCH[kernel.module.name] = arch
    return kernel


def compile_loaded_modules(cuda_archs: Iterable[int], module_dir: str | os.PathLike | None = None,
                           progress: Callable[[int, int], None] | None = None,
                           kernels: Iterable | None = None) -> list[Path]:
    """Compile every Warp module loaded so far for each CUDA architecture (e.g. 90 for H100 /
    H200), ahead of time and without a GPU (Warp's bundled NVRTC); returns the files written.

    Each architecture gets a CUBIN and a PTX for ``min(arch, Warp's PTX target)`` (at least the
    module's :func:`require_cuda_arch`; architectures below that are skipped): on a GPU,
    Warp loads PTX when the driver is at least as new as its CUDA toolkit, else CUBIN. Files go to
    Warp's kernel cache (the layout it loads from) unless ``module_dir`` is given. A module's
    binary is found at launch only if it holds the same kernels (generic kernels: the same
    overloads) as when it was compiled: run the workload first, then compile.
    ``progress(done, total)`` is called after each module. ``kernels``: compile only the modules
    of these Warp kernels.
    """
    wp = warp()
    from warp._src import context as _wp_context

    cuda_archs = check_cuda_archs(cuda_archs)
    modules = [m for m in _wp_context.user_modules.values()
               if any(not k.is_generic or k.overloads for k in m.kernels.values())]
    if kernels is not None:
        wanted = {id(k.module) for k in kernels}
        modules = [m for m in modules if id(m) in wanted]
    ptx_arch = wp.config.ptx_target_arch or _wp_context.runtime.default_ptx_arch
    written = []
    for done, module in enumerate(modules, 1):
        need = _MODULE_MIN_ARCH.get(module.name, 0)
        archs = [a for a in cuda_archs if a >= need]
        targets = sorted({(a, False) for a in archs} | {(max(min(a, ptx_arch), need), True) for a in archs})
        with warnings.catch_warnings():  # generic kernels never launched are skipped, as they should be
            warnings.filterwarnings("ignore", message="Generic kernels without overloads")
            for arch, use_ptx in targets:
                written += wp.compile_aot_module(module, arch=arch, module_dir=module_dir, use_ptx=use_ptx)
        if progress is not None:
            progress(done, len(modules))
    return written


def retain_freed_memory() -> bool:
    """Have glibc's malloc keep the memory freed tensors leave for later allocations instead of
    handing it back to the OS, process-wide and for good. By default every fresh tensor of more
    than a few MiB is new pages, one page fault per 4 KiB: a 100k-point CPU predict took ~30,000
    of them, ~0.1 s of kernel time on a 2-core box, each time. Worth it in a process that runs
    many CPU forwards (an evaluation, a server); the process then holds its peak heap until it
    exits. Returns whether it took effect (False where the C library is not glibc)."""
    try:
        mallopt = ctypes.CDLL(None).mallopt
    except (OSError, AttributeError, TypeError):  # no such C library or function (macOS, Windows)
        return False
    mallopt.argtypes = [ctypes.c_int, ctypes.c_int]
    mmap_threshold, trim_threshold = -3, -1  # glibc's M_MMAP_THRESHOLD, M_TRIM_THRESHOLD
    # blocks up to 1 GiB come from the heap (not their own mapping), and its top is never trimmed
    return bool(mallopt(mmap_threshold, 1 << 30)) and bool(mallopt(trim_threshold, (1 << 31) - 1))


# --------------------------------------------------------------------------------------------
# argument checks: every public kernel validates its inputs with these, so errors read alike


def check_tensor(name: str, value, *, ndim: int | None = None, last_dim: int | None = None,
                 shape_tail: Sequence[int] | None = None, dtypes: Iterable[torch.dtype] | None = None,
                 floating: bool = False, finite: bool = False) -> torch.Tensor:
    """Validate a tensor argument; raise ``TypeError`` / ``ValueError`` naming it."""
    if not isinstance(value, torch.Tensor):
        raise TypeError(f"{name} must be a torch.Tensor, got {type(value).__name__}")
    if ndim is not None and value.dim() != ndim:
        raise ValueError(f"{name} must have {ndim} dimensions, got shape {tuple(value.shape)}")
    if last_dim is not None and (value.dim() == 0 or value.shape[-1] != last_dim):
        raise ValueError(f"{name} must have a last dimension of {last_dim}, got shape {tuple(value.shape)}")
    if shape_tail is not None and tuple(value.shape[-len(shape_tail):]) != tuple(shape_tail):
        raise ValueError(f"{name} must have shape [..., {', '.join(map(str, shape_tail))}], "
                         f"got {tuple(value.shape)}")
    if floating and not value.is_floating_point():
        raise TypeError(f"{name} must be a floating-point tensor, got {value.dtype}")
    if dtypes is not None:
        dtypes = tuple(dtypes)
        if value.dtype not in dtypes:
            raise TypeError(f"{name} must have dtype in {[str(d) for d in dtypes]}, got {value.dtype}")
    if finite and value.numel() and not bool(torch.isfinite(value).all()):
        raise ValueError(f"{name} contains NaN or infinite values")
    return value


def check_finite(**tensors: torch.Tensor) -> None:
    """Raise ``ValueError`` naming the first given tensor holding a NaN or an infinity; one host
    read-back for all of them."""
    flags = [torch.isfinite(t).all() for t in tensors.values() if t.numel()]
    if not flags or bool(torch.stack(flags).all()):
        return
    name = next(k for k, t in tensors.items() if t.numel() and not bool(torch.isfinite(t).all()))
    raise ValueError(f"{name} contains NaN or infinite values")


def check_same_device(**tensors: torch.Tensor | None) -> torch.device:
    """All given tensors (None ignored) must share one device; returns it."""
    named = [(k, v) for k, v in tensors.items() if v is not None]
    device = named[0][1].device
    for k, v in named[1:]:
        if v.device != device:
            raise ValueError(f"{k} is on {v.device} but {named[0][0]} is on {device}; "
                             "move them to one device")
    return device


def check_positive(name: str, value: float) -> float:
    try:
        value = float(value)
    except (TypeError, ValueError):
        raise TypeError(f"{name} must be a number, got {type(value).__name__}") from None
    if not value > 0 or value == float("inf"):
        raise ValueError(f"{name} must be a positive finite number, got {value}")
    return value


def small_matrix(name: str, value, shape) -> np.ndarray:
    """A small parameter matrix (intrinsics, a pose; torch on any device or numpy) as a finite
    float64 numpy array of ``shape``: it is read on the host, being a handful of numbers."""
    if isinstance(value, torch.Tensor):
        value = value.detach().cpu().double().numpy()
    elif not isinstance(value, np.ndarray):
        raise TypeError(f"{name} must be a torch.Tensor or numpy array, got {type(value).__name__}")
    if value.shape != shape:
        raise ValueError(f"{name} must have shape {list(shape)}, got {list(value.shape)}")
    if not np.issubdtype(value.dtype, np.number):
        raise TypeError(f"{name} must be numeric, got {value.dtype}")
    value = value.astype(np.float64)
    if not np.isfinite(value).all():
        raise ValueError(f"{name} contains NaN or infinite values")
    return value

"""Max pooling over windows that do not overlap (kernel size = stride), through a kernel map's
output table, in two Warp kernels: the forward keeps each output's max and the offset it came
from (the first input at the max, as MinkowskiEngine's max pool), the backward sends each output
gradient to that one input. Each input lies in at most one window, so the backward writes every
input gradient element at most once: no atomics, no pair lists, no gathered copy of the inputs.
"""
# (no ``from __future__ import annotations``: Warp evaluates the kernels' annotations, which name
# a variable of the enclosing factory)
import functools

import torch
import warp as wp  # kernels are only defined here; runtime.launch initialises Warp on first use

from ..runtime import launch
from .tile_conv import WARP_FLOAT_TYPES

wp.set_module_options({"enable_backward": False})

MAX_VOLUME = 127  # offsets an int8 argmax holds


@functools.cache
def _window_max_kernel(dtype: torch.dtype):
    t = WARP_FLOAT_TYPES[dtype]

    @wp.kernel(module="unique")
    def window_max(feats: wp.array2d(dtype=t), table: wp.array2d(dtype=wp.int32),
                   out: wp.array2d(dtype=t), arg: wp.array2d(dtype=wp.int8)):
        o, c = wp.tid()
        best = t(0.0)
        found = int(-1)
        for k in range(table.shape[1]):
            i = table[o, k]
            if i >= 0 and i < feats.shape[0]:
                v = feats[i, c]
                if found < 0 or v > best:
                    best = v
                    found = k
        out[o, c] = best
        arg[o, c] = wp.int8(found)
    return window_max


@functools.cache
def _window_max_grad_kernel(dtype: torch.dtype):
    t = WARP_FLOAT_TYPES[dtype]

    @wp.kernel(module="unique")
    def window_max_grad(grad_out: wp.array2d(dtype=t), table: wp.array2d(dtype=wp.int32),
                        arg: wp.array2d(dtype=wp.int8), grad_in: wp.array2d(dtype=t)):
        o, c = wp.tid()
        k = int(arg[o, c])
        if k >= 0:
            grad_in[table[o, k], c] = grad_out[o, c]
    return window_max_grad


def every_kernel() -> list:
    """Every kernel of this module (each dtype): CUDA training's (a CPU run does not define them);
    ``python -m tun3d.precompile`` compiles them ahead of time."""
    return [make(dtype) for dtype in WARP_FLOAT_TYPES
            for make in (_window_max_kernel, _window_max_grad_kernel)]


def supports(feats: torch.Tensor, table: torch.Tensor) -> bool:
    """Whether the kernels here take feats [N, C] through table [n_out, K]."""
    return feats.dtype in WARP_FLOAT_TYPES and feats.dim() == 2 and table.shape[1] <= MAX_VOLUME


def window_max(feats: torch.Tensor, table: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """(out [n_out, C] in feats' dtype, arg int8 [n_out, C]): per output o and channel c the max
    of ``feats[table[o, k], c]`` over its offsets k with an input (entries outside [0, N) are
    none), and the first k reaching it; an output without inputs gives 0 and k = -1. The
    windows must not overlap (each input in at most one row of ``table``) for :func:`window_max_grad`."""
    feats = feats.contiguous()
    out = feats.new_empty(table.shape[0], feats.shape[1])
    arg = torch.empty(out.shape, dtype=torch.int8, device=feats.device)
    launch(_window_max_kernel(feats.dtype), tuple(out.shape), [feats, table, out, arg], feats.device)
    return out, arg


def window_max_grad(grad_out: torch.Tensor, table: torch.Tensor, arg: torch.Tensor,
                    n_in: int) -> torch.Tensor:
    """[n_in, C]: ``grad_out[o, c]`` at input ``table[o, arg[o, c]]``, zero elsewhere."""
    grad_out = grad_out.contiguous()
    grad_in = grad_out.new_zeros(n_in, grad_out.shape[1])
    launch(_window_max_grad_kernel(grad_out.dtype), tuple(grad_out.shape),
           [grad_out, table, arg, grad_in], grad_out.device)
    return grad_in

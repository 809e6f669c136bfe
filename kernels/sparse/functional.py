"""Sparse conv / transposed conv / max pool as plain functions on SparseTensor (autograd-aware).

Feature math is gather -> GEMM -> scatter: for each group of kernel offsets, one ``index_select``
of the source rows, one ``mm`` per offset into a shared buffer, one ``index_add_`` into the
destination; the identity offset (centre tap of a submanifold conv) is a plain GEMM. Everything
runs on the feats' device in the feats' dtype (under autocast: autocast's dtype), with torch's
accumulation (fp32 inside ``mm``). Weights are ``[K, C_in, C_out]`` with offsets ordered as in
:mod:`kernels.sparse.kmap` (x fastest).
"""
from __future__ import annotations

import torch

from ..runtime import check_tensor
from .kmap import KernelMap
from .tensor import SparseTensor

__all__ = ["conv", "conv_transpose", "max_pool", "kernel_from_dense", "kernel_to_dense"]

# rows x channels of one gathered block (bounds the temporary memory of a conv)
_BLOCK_ELEMENTS = 1 << 24


def _blocks(counts, channels: int):
    """Split offsets into consecutive groups of at most ``_BLOCK_ELEMENTS`` gathered elements.

    Yields ``(first_pair, last_pair, [(offset, start, stop), ...])`` with starts relative to
    ``first_pair``.
    """
    limit = max(1, _BLOCK_ELEMENTS // max(1, channels))
    group, begin, pos = [], 0, 0
    for k, n in enumerate(counts):
        if n == 0:
            continue
        if group and pos + n - begin > limit:
            yield begin, pos, group
            group, begin = [], pos
        group.append((k, pos - begin, pos + n - begin))
        pos += n
    if group:
        yield begin, pos, group


def _gather_mm_scatter(dst: torch.Tensor, src: torch.Tensor, weight: torch.Tensor,
                       src_idx: torch.Tensor, dst_idx: torch.Tensor, counts,
                       transpose: bool) -> None:
    """``dst[dst_idx] += src[src_idx] @ W[k]`` (``W[k].T`` if ``transpose``) per offset k."""
    c_out = dst.shape[1]
    for a, b, group in _blocks(counts, max(src.shape[1], c_out)):
        gathered = src.index_select(0, src_idx[a:b])
        buf = torch.empty(b - a, c_out, dtype=dst.dtype, device=dst.device)
        for k, s, e in group:
            torch.mm(gathered[s:e], weight[k].t() if transpose else weight[k], out=buf[s:e])
        dst.index_add_(0, dst_idx[a:b], buf)


def _weight_grad(grad_w: torch.Tensor, feats: torch.Tensor, grad_out: torch.Tensor,
                 kernel_map: KernelMap) -> None:
    """``grad_W[k] = feats[in_k].T @ grad_out[out_k]`` for every offset k (into ``grad_w``)."""
    if kernel_map.identity is not None:
        torch.mm(feats.t(), grad_out, out=grad_w[kernel_map.identity])
    for a, b, group in _blocks(kernel_map.counts, max(feats.shape[1], grad_out.shape[1])):
        gathered_in = feats.index_select(0, kernel_map.in_idx[a:b])
        gathered_out = grad_out.index_select(0, kernel_map.out_idx[a:b])
        for k, s, e in group:
            torch.mm(gathered_in[s:e].t(), gathered_out[s:e], out=grad_w[k])


def _map_features(feats: torch.Tensor, weight: torch.Tensor, kernel_map: KernelMap,
                  transpose: bool) -> torch.Tensor:
    """Forward (``transpose=False``: in -> out with W) or input-gradient (in <- out with W^T)
    feature pass of one kernel map."""
    if transpose:
        n_dst, c_dst, src_idx, dst_idx = (kernel_map.n_in, weight.shape[1], kernel_map.out_idx,
                                          kernel_map.in_idx)
    else:
        n_dst, c_dst, src_idx, dst_idx = (kernel_map.n_out, weight.shape[2], kernel_map.in_idx,
                                          kernel_map.out_idx)
    if kernel_map.identity is not None:
        w = weight[kernel_map.identity]
        dst = feats @ (w.t() if transpose else w)
    else:
        dst = feats.new_zeros(n_dst, c_dst)
    _gather_mm_scatter(dst, feats, weight, src_idx, dst_idx, kernel_map.counts, transpose)
    return dst


class _SparseConvFunction(torch.autograd.Function):
    """feats [N_in, C_in], weight [K, C_in, C_out] -> [N_out, C_out] through one kernel map."""

    @staticmethod
    def forward(ctx, feats, weight, kernel_map):
        device_type = feats.device.type
        with torch.autocast(device_type, enabled=False):
            w = weight.to(feats.dtype)
            out = _map_features(feats, w, kernel_map, transpose=False)
        ctx.kernel_map = kernel_map
        ctx.save_for_backward(feats, w)
        ctx.weight_dtype = weight.dtype
        return out

    @staticmethod
    def backward(ctx, grad_out):
        feats, w = ctx.saved_tensors
        kernel_map = ctx.kernel_map
        grad_out = grad_out.to(feats.dtype).contiguous()
        grad_feats = grad_w = None
        with torch.autocast(grad_out.device.type, enabled=False):
            if ctx.needs_input_grad[0]:
                grad_feats = _map_features(grad_out, w, kernel_map, transpose=True)
            if ctx.needs_input_grad[1]:
                grad_w = torch.zeros_like(w)
                _weight_grad(grad_w, feats, grad_out, kernel_map)
                grad_w = grad_w.to(ctx.weight_dtype)
        return grad_feats, grad_w, None


def _compute_dtype(feats: torch.Tensor) -> torch.dtype:
    device_type = feats.device.type
    if torch.is_autocast_enabled(device_type):
        return torch.get_autocast_dtype(device_type)
    return feats.dtype


def _check_weight(x: SparseTensor, weight: torch.Tensor, kernel_size: int) -> None:
    if not isinstance(x, SparseTensor):
        raise TypeError(f"x must be a SparseTensor, got {type(x).__name__}")
    check_tensor("weight", weight, ndim=3, floating=True)
    volume = kernel_size ** x.dimension
    if weight.shape[0] != volume or weight.shape[1] != x.feats.shape[1]:
        raise ValueError(f"weight must have shape [{volume}, {x.feats.shape[1]}, C_out] for "
                         f"kernel size {kernel_size} on {x.feats.shape[1]} channels in "
                         f"{x.dimension}D, got {tuple(weight.shape)}")
    if weight.device != x.device:
        raise ValueError(f"weight is on {weight.device} but feats are on {x.device}")


def _check_geometry(kernel_size: int, stride: int) -> None:
    for name, v in (("kernel_size", kernel_size), ("stride", stride)):
        if isinstance(v, bool) or not isinstance(v, int) or v < 1:
            raise ValueError(f"{name} must be a positive int, got {v!r}")


def _apply(x: SparseTensor, weight: torch.Tensor, bias, kernel_map: KernelMap,
           out_key: int) -> SparseTensor:
    feats = x.feats.to(_compute_dtype(x.feats))
    out = _SparseConvFunction.apply(feats, weight, kernel_map)
    if bias is not None:
        out = out + bias.reshape(1, -1).to(out.dtype)
    return SparseTensor._derived(out, x.manager, out_key)


def conv(x: SparseTensor, weight: torch.Tensor, kernel_size: int, stride: int = 1,
         bias: torch.Tensor | None = None) -> SparseTensor:
    """Sparse conv (cross-correlation). stride 1: submanifold (output coords = input coords);
    stride s > 1: output coords ``floor(c / (s*ts)) * (s*ts)`` at tensor stride ``s*ts``.
    Kernel offsets are scaled by the input tensor stride ``ts``. weight: [k^D, C_in, C_out]."""
    _check_geometry(kernel_size, stride)
    _check_weight(x, weight, kernel_size)
    manager, key = x.manager, x.coord_key
    if stride == 1:
        return _apply(x, weight, bias, manager.submanifold_map(key, kernel_size), key)
    out_key = manager.downsample(key, stride)
    return _apply(x, weight, bias, manager.strided_map(key, out_key, kernel_size), out_key)


def conv_transpose(x: SparseTensor, weight: torch.Tensor, kernel_size: int, stride: int = 1,
                   bias: torch.Tensor | None = None, generative: bool = False,
                   target: SparseTensor | None = None) -> SparseTensor:
    """Sparse transposed conv to tensor stride ``ts / stride`` (``out[c + offset] += in[c] @ W``,
    offsets scaled by the output stride; the adjoint of :func:`conv` with the same geometry).

    generative=True: every offset of every input voxel becomes an output voxel (MinkowskiEngine's
    generative transposed conv), output sorted by (batch, x, y, z). Otherwise the output coords are
    ``target``'s, or the manager's default set at the output stride (the input's own
    downsampling chain); stride 1 keeps the input coords.
    """
    _check_geometry(kernel_size, stride)
    _check_weight(x, weight, kernel_size)
    if x.stride % stride:
        raise ValueError(f"tensor stride {x.stride} is not divisible by stride {stride}")
    manager, key = x.manager, x.coord_key
    if generative:
        if target is not None:
            raise ValueError("target is only used when generative=False")
        out_key, kernel_map = manager.generative(key, kernel_size, stride)
        return _apply(x, weight, bias, kernel_map, out_key)
    out_stride = x.stride // stride
    if target is not None:
        if not isinstance(target, SparseTensor) or target.manager is not manager \
                or target.stride != out_stride:
            raise ValueError(f"target must be a SparseTensor of the same manager at tensor stride "
                             f"{out_stride}")
        out_key = target.coord_key
    elif stride == 1:
        out_key = key
    else:
        out_key = manager.default_key(x.dimension, out_stride)
    return _apply(x, weight, bias, manager.transposed_map(key, out_key, kernel_size), out_key)


def max_pool(x: SparseTensor, kernel_size: int, stride: int = 1) -> SparseTensor:
    """Max over the existing voxels of each window (same windows and output coords as
    :func:`conv`); an output whose window holds no voxel (only possible for kernel 1) is 0."""
    _check_geometry(kernel_size, stride)
    if not isinstance(x, SparseTensor):
        raise TypeError(f"x must be a SparseTensor, got {type(x).__name__}")
    manager, key = x.manager, x.coord_key
    if stride == 1:
        out_key, kernel_map = key, manager.submanifold_map(key, kernel_size)
    else:
        out_key = manager.downsample(key, stride)
        kernel_map = manager.strided_map(key, out_key, kernel_size)
    in_idx, out_idx = kernel_map.all_pairs()
    channels = x.feats.shape[1]
    out = x.feats.new_zeros(kernel_map.n_out, channels).scatter_reduce(
        0, out_idx.unsqueeze(1).expand(-1, channels), x.feats.index_select(0, in_idx), "amax",
        include_self=False)
    return SparseTensor._derived(out, manager, out_key)


def kernel_from_dense(weight: torch.Tensor, transposed: bool = False) -> torch.Tensor:
    """torch dense conv weight -> sparse kernel [k^D, C_in, C_out].

    ``weight`` is ``[C_out, C_in, k, ...]`` (``F.conv3d``/``conv2d``) or, with ``transposed``,
    ``[C_in, C_out, k, ...]`` (``F.conv_transpose3d``/``2d``). On a dense grid the sparse conv with
    the result equals ``F.conv3d`` with ``padding=k//2`` (odd k).
    """
    dim = weight.dim() - 2
    cin_cout = (0, 1) if transposed else (1, 0)
    spatial = tuple(range(weight.dim() - 1, 1, -1))  # (k_z, k_y, k_x): x varies fastest
    w = weight.permute(*spatial, *cin_cout)
    return w.reshape(-1, weight.shape[cin_cout[0]], weight.shape[cin_cout[1]]).contiguous()


def kernel_to_dense(kernel: torch.Tensor, dim: int, transposed: bool = False) -> torch.Tensor:
    """Inverse of :func:`kernel_from_dense`: [k^D, C_in, C_out] -> torch's dense layout."""
    k = round(kernel.shape[0] ** (1.0 / dim))
    if k ** dim != kernel.shape[0]:
        raise ValueError(f"kernel volume {kernel.shape[0]} is not a {dim}D cube")
    w = kernel.reshape(*([k] * dim), kernel.shape[1], kernel.shape[2])  # [kz, ky, kx, Cin, Cout]
    spatial = tuple(range(dim - 1, -1, -1))
    order = (dim, dim + 1) if transposed else (dim + 1, dim)
    return w.permute(*order, *spatial).contiguous()

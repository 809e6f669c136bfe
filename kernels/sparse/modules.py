"""torch.nn modules on SparseTensor: thin wrappers of :mod:`kernels.sparse.functional`.

Parameter names follow MinkowskiEngine (``kernel`` [k^D, C_in, C_out], ``bias`` [1, C_out],
``bn`` inside BatchNorm) so state dicts read alike.
"""
from __future__ import annotations

import torch
from torch import nn

from . import functional as F
from .tensor import SparseTensor

__all__ = ["Conv3d", "Conv2d", "ConvTranspose3d", "ConvTranspose2d", "MaxPool3d", "MaxPool2d",
           "BatchNorm", "ReLU", "ConvNorm", "conv_norm", "fold_batchnorm"]


# Inference folds a BatchNorm into the conv before it (:func:`conv_norm`); False runs them apart
# (``bench.model_speed --no-fold`` measures the difference).
FOLD_BATCHNORM = True


class _ConvBase(nn.Module):
    dimension = 3

    def __init__(self, in_channels: int, out_channels: int, kernel_size: int, stride: int = 1,
                 bias: bool = False):
        super().__init__()
        for name, v in (("in_channels", in_channels), ("out_channels", out_channels),
                        ("kernel_size", kernel_size), ("stride", stride)):
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise ValueError(f"{name} must be a positive int, got {v!r}")
        self.in_channels, self.out_channels = in_channels, out_channels
        self.kernel_size, self.stride = kernel_size, stride
        self.kernel = nn.Parameter(torch.empty(kernel_size ** self.dimension, in_channels,
                                               out_channels))
        self.bias = nn.Parameter(torch.zeros(1, out_channels)) if bias else None
        self.reset_parameters()

    def reset_parameters(self) -> None:
        """Kaiming normal (fan_out, relu) as MinkowskiEngine/TR3D backbones; bias 0."""
        nn.init.kaiming_normal_(self.kernel, mode="fan_out", nonlinearity="relu")
        if self.bias is not None:
            nn.init.zeros_(self.bias)

    def forward(self, x: SparseTensor) -> SparseTensor:
        return self.run(x, self.kernel, self.bias)

    def run(self, x: SparseTensor, kernel: torch.Tensor, bias: torch.Tensor | None,
            *args, relu: bool = False, residual: SparseTensor | None = None) -> SparseTensor:
        """This conv's geometry with the given kernel [k^D, C_in, C_out] and bias ([1, C_out] or
        [C_out]), plus ``residual`` if given, then a ReLU if ``relu``."""
        raise NotImplementedError

    @property
    def weight(self) -> nn.Parameter:
        """Alias of ``kernel`` ([k^D, C_in, C_out])."""
        return self.kernel

    def extra_repr(self) -> str:
        return (f"{self.in_channels}, {self.out_channels}, kernel_size={self.kernel_size}, "
                f"stride={self.stride}, bias={self.bias is not None}")


class Conv3d(_ConvBase):
    """Sparse conv: stride 1 submanifold, stride s > 1 onto ``floor(c/(s*ts))*(s*ts)``."""

    def run(self, x: SparseTensor, kernel: torch.Tensor, bias: torch.Tensor | None,
            relu: bool = False, residual: SparseTensor | None = None) -> SparseTensor:
        return F.conv(x, kernel, self.kernel_size, self.stride, bias, relu, residual)


class Conv2d(Conv3d):
    """Conv3d's 2D counterpart (for BEV tensors, coords (batch, x, y))."""
    dimension = 2


class ConvTranspose3d(_ConvBase):
    """Sparse transposed conv to tensor stride ``ts / stride``.

    generative=True: new output voxels at every kernel offset of every input voxel (TR3D neck);
    else onto a known finer set: ``target``'s coords if given to forward, else the manager's
    default set at that stride.
    """

    def __init__(self, in_channels: int, out_channels: int, kernel_size: int, stride: int = 1,
                 bias: bool = False, generative: bool = False):
        super().__init__(in_channels, out_channels, kernel_size, stride, bias)
        self.generative = bool(generative)

    def forward(self, x: SparseTensor, target: SparseTensor | None = None) -> SparseTensor:
        return self.run(x, self.kernel, self.bias, target)

    def run(self, x: SparseTensor, kernel: torch.Tensor, bias: torch.Tensor | None,
            target: SparseTensor | None = None, relu: bool = False,
            residual: SparseTensor | None = None) -> SparseTensor:
        return F.conv_transpose(x, kernel, self.kernel_size, self.stride, bias, self.generative,
                                target, relu, residual)

    def extra_repr(self) -> str:
        return super().extra_repr() + f", generative={self.generative}"


class ConvTranspose2d(ConvTranspose3d):
    dimension = 2


class MaxPool3d(nn.Module):
    """Sparse max pool (``stride`` defaults to ``kernel_size`` as in torch)."""

    def __init__(self, kernel_size: int, stride: int | None = None):
        super().__init__()
        self.kernel_size = kernel_size
        self.stride = kernel_size if stride is None else stride

    def forward(self, x: SparseTensor) -> SparseTensor:
        return F.max_pool(x, self.kernel_size, self.stride)

    def extra_repr(self) -> str:
        return f"kernel_size={self.kernel_size}, stride={self.stride}"


MaxPool2d = MaxPool3d  # the pooling code is dimension-agnostic


class BatchNorm(nn.Module):
    """``torch.nn.BatchNorm1d`` over the feats [N, C] (statistics over all voxels of the batch)."""

    def __init__(self, num_features: int, eps: float = 1e-5, momentum: float = 0.1,
                 affine: bool = True, track_running_stats: bool = True):
        super().__init__()
        self.bn = nn.BatchNorm1d(num_features, eps, momentum, affine, track_running_stats)

    def forward(self, x: SparseTensor) -> SparseTensor:
        return x._with_feats(self.bn(x.feats))

    def folded(self, conv: _ConvBase, dtype: torch.dtype | None = None
               ) -> tuple[torch.Tensor, torch.Tensor] | None:
        """``(kernel, bias [C_out])`` of one conv equal to ``self(conv(x))`` in inference, in
        ``dtype`` if given (see :func:`fold_batchnorm`), or None."""
        params = conv._parameters  # read directly: nn.Module attribute look-ups are host time here
        return fold_batchnorm(self.bn, params["kernel"], params.get("bias"), self.__dict__, dtype)


def fold_batchnorm(bn: nn.BatchNorm1d, weight: torch.Tensor, bias: torch.Tensor | None,
                   cache: dict, dtype: torch.dtype | None = None
                   ) -> tuple[torch.Tensor, torch.Tensor] | None:
    """``(weight', bias')`` of the linear map ``bn(x @ weight + bias)`` in inference: the
    normalisation's scale ``gamma / sqrt(var + eps)`` multiplied into ``weight``'s output channels
    (its last dimension: a sparse kernel [K, C_in, C_out] or a matrix [C_in, C_out]) and its shift
    into a bias [C_out], computed in the parameters' dtype and then cast to ``dtype`` if given
    (the compute dtype under autocast: the cast each conv would make per call, made once). None
    where the normalisation is not a fixed affine map or a gradient may be recorded (training
    mode, no running statistics, autograd on, ``FOLD_BATCHNORM`` off), and for ``dtype`` bfloat16:
    its 8-bit mantissa rounds the folded shift and the shifted output, which widened the shipped
    model's wall-score error against fp32 from 0.0066 (apart) to 0.0095 (folded) on a held-out
    room on CPU and past the 0.01 bf16 tolerance on an H200. Kept in ``cache`` (the
    caller's ``__dict__``) until a tensor involved changes (in place, e.g. an optimizer step or
    ``load_state_dict``, or by ``to()``) or another ``dtype`` is asked for."""
    if bn.training or torch.is_grad_enabled() or not FOLD_BATCHNORM or dtype == torch.bfloat16:
        return None
    norm_params, stats = bn._parameters, bn._buffers
    mean, var = stats.get("running_mean"), stats.get("running_var")
    if var is None:
        return None
    gamma, beta = norm_params.get("weight"), norm_params.get("bias")
    if dtype == weight.dtype:
        dtype = None  # one cache entry for "the parameters' dtype", asked for either way
    key = [(t.data_ptr(), t._version) for t in (weight, bias, gamma, beta, mean, var)
           if t is not None] + [dtype]
    cached = cache.get("_folded")
    if cached is None or cached[0] != key:
        scale = var.add(bn.eps).rsqrt()
        if gamma is not None:
            scale = scale * gamma
        shift = (-mean if bias is None else bias.reshape(-1) - mean) * scale
        if beta is not None:
            shift = shift + beta
        weight = weight * scale
        if dtype is not None:
            weight, shift = weight.to(dtype), shift.to(dtype)
        cached = key, (weight, shift)
        cache["_folded"] = cached
    return cached[1]


class ReLU(nn.Module):
    def __init__(self, inplace: bool = False):
        super().__init__()
        self.inplace = inplace

    def forward(self, x: SparseTensor) -> SparseTensor:
        return x._with_feats(torch.relu_(x.feats) if self.inplace else torch.relu(x.feats))


def conv_norm(conv: _ConvBase, norm: BatchNorm, x: SparseTensor, *args, relu: bool = False,
              residual: SparseTensor | None = None) -> SparseTensor:
    """``norm(conv(x, *args))``, plus ``residual`` if given (a ResNet block's shortcut), then a
    ReLU if ``relu``; in inference one conv with the normalisation folded in
    (:meth:`BatchNorm.folded`) and the residual and ReLU in its GEMM where the layout allows: no
    normalisation, add or ReLU pass, their host time and launches saved."""
    if not isinstance(conv, _ConvBase) or not isinstance(norm, BatchNorm):
        raise TypeError(f"conv_norm takes a sparse conv and a kernels.sparse.BatchNorm, got "
                        f"{type(conv).__name__} and {type(norm).__name__}")
    folded = norm.folded(conv, F.compute_dtype(x.feats))
    if folded is None:
        out = norm(conv(x, *args))
        if residual is not None:
            out = out + residual
        return out._with_feats(torch.relu(out.feats)) if relu else out
    return conv.run(x, *folded, *args, relu=relu, residual=residual)


class ConvNorm(nn.Sequential):
    """conv, BatchNorm, then ReLU (children ``0``, ``1`` as in the ``nn.Sequential(conv,
    BatchNorm, ReLU)`` it replaces: same state dict); inference runs the folded conv with the
    ReLU in its GEMM (:func:`conv_norm`)."""

    def __init__(self, conv: _ConvBase):
        super().__init__(conv, BatchNorm(conv.out_channels))

    def forward(self, x: SparseTensor, *args) -> SparseTensor:
        conv, norm = self
        return conv_norm(conv, norm, x, *args, relu=True)

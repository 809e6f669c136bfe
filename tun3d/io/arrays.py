"""Argument normalisation shared by the exporters and the metrics."""
import numpy as np
import torch


def as_array(value, name, dtype, tail, finite=True):
    """numpy array of a numpy/torch/list `value` with shape [K, *tail] (None or empty -> [0, *tail]).

    Raises ValueError naming `name` on a wrong shape or (with `finite`) NaN/inf entries.
    """
    if value is None:
        return np.zeros((0, *tail), dtype=dtype)
    if isinstance(value, torch.Tensor):
        value = value.detach().cpu().numpy()
    arr = np.asarray(value, dtype=dtype)
    if arr.size == 0:
        arr = arr.reshape((0, *tail))
    if arr.ndim != 1 + len(tail) or arr.shape[1:] != tuple(tail):
        shape = "".join(f", {t}" for t in tail)
        raise ValueError(f"{name} must have shape [K{shape}], got {tuple(arr.shape)}")
    if finite and arr.dtype.kind == "f" and not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} contains non-finite values")
    return arr

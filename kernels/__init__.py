"""kernels: a small spconv-like library of Taichi/Warp kernels with torch autograd wrappers.

Importable on its own (no tun3d import). Every function takes torch tensors and returns torch
tensors on the caller's device. Names are imported lazily, so ``import kernels`` is cheap and
Warp/Taichi start only when a kernel first runs.
"""
from importlib import import_module

_EXPORTS = {
    "voxelize": "kernels.voxelization",
    "nms_boxes": "kernels.nms",
    "nms_walls": "kernels.nms",
    "box_iou": "kernels.nms",
    "TSDFVolume": "kernels.tsdf",
    "render": "kernels.raycast",
    "RayCaster": "kernels.raycast",
    "sparse": "kernels.sparse",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name):
    module = _EXPORTS.get(name)
    if module is None:
        raise AttributeError(f"module 'kernels' has no attribute {name!r}")
    value = import_module(module)
    return value if module == f"kernels.{name}" else getattr(value, name)

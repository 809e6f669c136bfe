"""The TUN3D network: backbone, neck, detection and layout heads, targets, losses, decoding.

Names are imported lazily so that ``import tun3d.model`` stays cheap.
"""
from importlib import import_module

_EXPORTS = {
    "TUN3D": "tun3d.model.tun3d",
    "collate": "tun3d.model.batch",
    "Batch": "tun3d.model.batch",
    "ModelConfig": "tun3d.model.configs",
    "DatasetSpec": "tun3d.model.configs",
    "InferenceConfig": "tun3d.model.configs",
    "get_config": "tun3d.model.configs",
    "get_wall_param": "tun3d.model.walls",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name):
    module = _EXPORTS.get(name)
    if module is None:
        raise AttributeError(f"module 'tun3d.model' has no attribute {name!r}")
    return getattr(import_module(module), name)

"""The TUN3D network: backbone, neck, detection and layout heads, targets, losses, decoding.

Names are imported lazily so that ``import tun3d.model`` stays cheap.
"""
from tun3d.lazy import lazy_getattr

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


__getattr__ = lazy_getattr("tun3d.model", _EXPORTS)

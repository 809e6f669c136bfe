"""TUN3D: joint 3D object detection and room layout estimation.

``tun3d.TUN3D`` (the network, ``tun3d.model.tun3d``) is imported lazily on first use.
"""
from tun3d.lazy import lazy_getattr

_EXPORTS = {"TUN3D": "tun3d.model.tun3d"}
__all__ = sorted(_EXPORTS)
__getattr__ = lazy_getattr("tun3d", _EXPORTS)

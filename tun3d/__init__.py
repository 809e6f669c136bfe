"""TUN3D: joint 3D object detection and room layout estimation.

``tun3d.TUN3D`` (the network, ``tun3d.model.tun3d``) is imported lazily on first use.
"""


def __getattr__(name):
    if name == "TUN3D":
        from .model.tun3d import TUN3D
        return TUN3D
    raise AttributeError(f"module 'tun3d' has no attribute {name!r}")

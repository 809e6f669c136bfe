"""Outputs of TUN3D: JSON, SpatialLM layout text, PLY point clouds, GLB scenes, headless pictures.

Names are imported lazily, so `tun3d.io.spatiallm` or `tun3d.io.arrays` do not pull in trimesh/OpenCV.
"""
from tun3d.lazy import lazy_getattr

_EXPORTS = {
    "to_json": "tun3d.io.export", "from_json": "tun3d.io.export", "write_ply": "tun3d.io.export",
    "write_scene_glb": "tun3d.io.export", "bev_png": "tun3d.io.plots", "render_png": "tun3d.io.plots",
    "format_layout": "tun3d.io.spatiallm", "parse_layout": "tun3d.io.spatiallm",
}

__all__ = sorted(_EXPORTS)


__getattr__ = lazy_getattr("tun3d.io", _EXPORTS)

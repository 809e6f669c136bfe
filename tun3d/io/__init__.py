"""Outputs of TUN3D: JSON, SpatialLM layout text, PLY point clouds, GLB scenes, headless pictures."""
from tun3d.io.export import from_json, to_json, write_ply, write_scene_glb
from tun3d.io.plots import bev_png, render_png
from tun3d.io.spatiallm import format_layout, parse_layout

__all__ = ["bev_png", "format_layout", "from_json", "parse_layout", "render_png", "to_json", "write_ply",
           "write_scene_glb"]

"""Synthetic indoor scenes with exact ground truth, RGB-D frames and a ScanNet-format writer.

- ``generate_scene(seed, ...)``: a room, its furniture, a scan-like point cloud -> scene dict
  (doors and windows are openings in the walls; ``floor_quads(plan)`` covers the floor exactly)
- ``trajectory(scene, n_frames, seed)``: a head-height walk -> cam2world [T,4,4]
- ``render_frames(scene, cam2world)``: RGB-D frames along it (kernels.raycast)
- ``write_scannet_tree(scenes, out_dir)``, ``ensure_synthetic_tree(root, {split: (n, seed)})``;
  read a tree with ``tun3d.data.build_dataset("synthetic", root, split)``
- CLI: ``python -m tun3d.data.synthetic --out DIR --scenes N --seed S [--frames K]``
"""
from tun3d.data.synthetic.furniture import NYU40_IDS, ROOM_RECIPES, SCANNET18
from tun3d.data.synthetic.generator import SHAPES, floor_plan, floor_quads, generate_scene
from tun3d.data.synthetic.trajectory import (OUTSIDE_COLOR, SCANNET_K, SCANNET_SIZE, look_pose, render_frames,
                                             trajectory)
from tun3d.data.synthetic.writer import ensure_synthetic_tree, write_posed_images, write_scannet_tree

__all__ = ["generate_scene", "floor_plan", "floor_quads", "trajectory", "look_pose", "render_frames",
           "write_scannet_tree", "write_posed_images", "ensure_synthetic_tree", "SCANNET18",
           "NYU40_IDS", "ROOM_RECIPES", "SHAPES", "SCANNET_K", "SCANNET_SIZE", "OUTSIDE_COLOR"]

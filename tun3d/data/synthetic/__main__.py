"""CLI: generate synthetic rooms and write them as a ScanNet (mmdet3d v1.1 / TUN3D) tree."""
from __future__ import annotations

import argparse
import time

from tqdm import tqdm

from tun3d.data.synthetic.furniture import ROOM_RECIPES
from tun3d.data.synthetic.generator import SHAPES, generate_scene
from tun3d.data.synthetic.writer import write_scannet_tree


def main(argv=None):
    parser = argparse.ArgumentParser(
        prog="python -m tun3d.data.synthetic",
        description="Generate synthetic indoor rooms (rectangle/L/T/U floor plans, ScanNet-18 furniture, "
                    "doors, windows) with exact ground truth (axis-aligned boxes, wall quads, floor and "
                    "ceiling) and scan-like point clouds, and write them in the preprocessed ScanNet layout: "
                    "points/, instance_mask/, semantic_mask/ (nyu40 ids), synthetic_infos_<split>.pkl, and "
                    "with --frames posed_images/<scene>/<i>.jpg|.png|.txt + intrinsic.txt (640x480). "
                    "Scene i uses seed S+i, so a tree is reproducible.")
    parser.add_argument("--out", required=True, help="output folder (created)")
    parser.add_argument("--scenes", type=int, default=10, help="number of scenes (default 10)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the first scene (default 0)")
    parser.add_argument("--frames", type=int, default=0,
                        help="RGB-D frames rendered per scene along a camera walk (default 0: none)")
    parser.add_argument("--split", default="train", help="infos file name: synthetic_infos_<split>.pkl")
    parser.add_argument("--max-points", type=int, default=100_000, help="points per scene at most")
    parser.add_argument("--points-spacing", type=float, default=0.01, help="dedupe grid in metres (0.01)")
    parser.add_argument("--shape", choices=SHAPES, default=None, help="floor plan (default: random)")
    parser.add_argument("--room-type", choices=sorted(ROOM_RECIPES), default=None,
                        help="furniture recipe (default: random)")
    parser.add_argument("--device", default="cpu", help="device for rendering frames (cpu or cuda)")
    args = parser.parse_args(argv)
    if args.scenes < 1:
        parser.error("--scenes must be >= 1")
    if args.frames < 0:
        parser.error("--frames must be >= 0")
    if args.max_points < 1:
        parser.error("--max-points must be >= 1")
    if not args.points_spacing > 0:
        parser.error("--points-spacing must be a positive number of metres")

    start = time.time()
    scenes = (generate_scene(args.seed + i, shape=args.shape, room_type=args.room_type,
                             points_spacing=args.points_spacing, max_points=args.max_points)
              for i in range(args.scenes))
    path = write_scannet_tree(tqdm(scenes, total=args.scenes, desc="scenes", unit="scene"), args.out,
                              split=args.split, with_frames=args.frames, frame_seed=args.seed,
                              device=args.device)
    print(f"wrote {args.scenes} scenes to {args.out} ({path}) in {time.time() - start:.1f} s")


if __name__ == "__main__":
    main()

"""Where ``eval.run`` gets its scenes, and how each modality turns a scene into a point cloud."""
from __future__ import annotations

import os

import numpy as np
import torch

from tun3d.data.dataset import build_dataset
from tun3d.predict import resolve_device


class SyntheticScenes(torch.utils.data.Dataset):
    """Generated synthetic scenes with seeds ``first_seed .. first_seed + n - 1`` (held out from
    training, whose seeds start at 0). ``frames`` > 0 also renders that many RGB-D frames along a
    walk through the room (for the image modalities)."""

    dataset = "synthetic"

    def __init__(self, n: int, first_seed: int, frames: int = 0):
        from tun3d.data.synthetic import SCANNET18
        self.n, self.first_seed, self.frames = n, first_seed, frames
        self.classes = SCANNET18

    def __len__(self):
        return self.n

    def __getitem__(self, i):
        from tun3d.data.synthetic import generate_scene, render_frames, trajectory
        seed = self.first_seed + i
        scene = generate_scene(seed)
        scene["dataset"] = "synthetic"
        if self.frames:
            poses = trajectory(scene, self.frames, seed=seed)
            rendered = render_frames(scene, poses)
            scene["frames"] = {"depth": rendered["depth"], "color": rendered["color"], "cam2world": poses}
        return scene


def _rgbd_frames(scene, n_frames):
    """Sensor-depth frames of a scene: rendered (synthetic) or its posed_images folder."""
    from tun3d.data.synthetic import SCANNET_K
    from tun3d.recon.rgbd import frames_from_arrays, read_posed_images
    if "frames" in scene:
        f = scene["frames"]
        return frames_from_arrays(f["depth"], f["color"], SCANNET_K, f["cam2world"])
    if scene.get("frames_dir"):
        return read_posed_images(scene["frames_dir"], n=n_frames)
    raise ValueError(f"scene {scene['name']!r} has no RGB-D frames (no posed_images/<scene> folder)")


def make_reconstruction(modality: str, dust3r_path: str | None, n_frames: int, device):
    """``scene -> points [N,6]`` for an image modality (None for ``points``).

    posed without DUSt3R: TSDF fusion of the sensor depth with the given poses (the RGB-D path);
    posed with DUSt3R: DUSt3R pointmaps with the poses preset; unposed: DUSt3R + global alignment
    + TSDF, aligned to the ground-truth frame as the evaluation protocol does.
    """
    if modality == "points":
        return None
    from tun3d.recon.rgbd import fuse_rgbd
    if modality == "posed" and dust3r_path is None:
        def fuse(scene):
            frames = _rgbd_frames(scene, n_frames)
            return fuse_rgbd(frames, device=device, axis_align=scene.get("axis_align_matrix"))
        return fuse
    if dust3r_path is None:
        raise ValueError("the unposed modality needs a DUSt3R checkpoint: --dust3r PATH "
                         "(DUSt3R_ViTLarge_BaseDecoder_512_dpt from naver on Hugging Face)")
    from tun3d.recon.dust3r import load_dust3r
    from tun3d.recon.pipelines import posed_points, unposed_points
    model = load_dust3r(dust3r_path, device=device)

    def with_dust3r(scene):
        frames = _rgbd_frames(scene, n_frames)
        images = [f.color for f in frames]
        poses = np.stack([f.cam2world for f in frames])
        if modality == "posed":
            return posed_points(images, poses, model)
        return unposed_points(images, model, alignment="gt", gt_cam2world=poses, gt_depth0=frames[0].depth)
    return with_dust3r


def scene_source(args):
    """(scenes, class names, reconstruct-or-None) for the eval CLI's arguments."""
    device = resolve_device(args.device)
    if args.data_root is None:
        if args.dataset != "synthetic":
            raise ValueError(f"--dataset {args.dataset} needs --data-root")
        frames = args.frames if args.modality != "points" else 0
        scenes = SyntheticScenes(args.scenes or 20, args.seed, frames)
    else:
        if not os.path.isdir(args.data_root):
            raise FileNotFoundError(f"data root {args.data_root!r} does not exist")
        scenes = build_dataset(args.dataset, args.data_root, args.split, augment=False)
        if args.scenes is not None:
            subset = torch.utils.data.Subset(scenes, range(min(args.scenes, len(scenes))))
            subset.classes = scenes.classes
            scenes = subset
    return scenes, tuple(scenes.classes), make_reconstruction(args.modality, args.dust3r, args.frames, device)

"""Write synthetic scenes as a ScanNet tree in the mmdet3d v1.1 / TUN3D layout.

Read such a tree with ``tun3d.data.build_dataset("synthetic", out_dir, split)`` (the ScanNet reader).

Layout under ``out_dir`` (as mmdet3d's preprocessed ScanNet plus TUN3D's layout keys):
- ``points/<scene>.bin``: float32 [N,6] xyzrgb raw bytes (rgb 0-255; the synthetic frame is
  already aligned, so ``axis_align_matrix`` is the identity)
- ``instance_mask/<scene>.bin``: int64 [N], box index + 1 (0 = wall, floor, ceiling), as ScanNet
- ``semantic_mask/<scene>.bin``: int64 [N], raw nyu40 ids (ScanNet's; wall 1, floor 2, ceiling 22)
- ``synthetic_infos_<split>.pkl``: ``{"metainfo": {...}, "data_list": [...]}`` with per scene
  ``lidar_points``, ``pts_instance_mask_path``, ``pts_semantic_mask_path``, ``axis_align_matrix``,
  ``instances`` (``bbox_3d`` [cx,cy,cz,dx,dy,dz], ``bbox_label_3d``), ``layout_verts`` (walls, each
  4 x [x,y,z] = a_bottom, b_bottom, a_top, b_top), ``horizontal_quads``, ``n_quads_eval``
- ``posed_images/<scene>/<i>.jpg`` colour, ``<i>.png`` uint16 depth in mm (0 = none), ``<i>.txt``
  cam2world 4x4, ``intrinsic.txt`` 4x4 (when frames are asked for)
"""
from __future__ import annotations

import os
import pickle
from typing import Iterable

import cv2
import numpy as np
from tqdm import tqdm

from tun3d.data.synthetic.furniture import NYU40_CEILING, NYU40_FLOOR, NYU40_IDS, NYU40_WALL, SCANNET18
from tun3d.data.synthetic.generator import generate_scene, scene_name
from tun3d.data.synthetic.mesh import KIND_CEILING, KIND_FLOOR, KIND_WALL
from tun3d.data.synthetic.trajectory import SCANNET_K, render_frames, trajectory

__all__ = ["write_scannet_tree", "write_posed_images", "ensure_synthetic_tree", "infos_name"]


def infos_name(split: str) -> str:
    return f"synthetic_infos_{split}.pkl"


def _nyu40(scene) -> np.ndarray:
    """Per-point raw nyu40 ids: objects by class, structure by the kind of face it lies on."""
    sem = np.asarray(scene["semantic_mask"], np.int64)
    out = np.asarray(NYU40_IDS, np.int64)[np.maximum(sem, 0)]
    kind = scene["face_kind"][scene["point_face"]]
    for k, nyu in ((KIND_WALL, NYU40_WALL), (KIND_FLOOR, NYU40_FLOOR), (KIND_CEILING, NYU40_CEILING)):
        out[(sem < 0) & (kind == k)] = nyu
    return out


def write_posed_images(folder: str, colors, depths, cam2world, K=SCANNET_K) -> None:
    """Frames -> ``folder/<i>.jpg|.png|.txt`` + ``intrinsic.txt``.

    colors uint8 [T,H,W,3] RGB, depths float [T,H,W] metres (0 = none), cam2world [T,4,4], K [3,3].
    """
    os.makedirs(folder, exist_ok=True)
    K4 = np.eye(4)
    K4[:3, :3] = K
    np.savetxt(os.path.join(folder, "intrinsic.txt"), K4, fmt="%.6f")
    for i, (color, depth, pose) in enumerate(zip(colors, depths, cam2world)):
        cv2.imwrite(os.path.join(folder, f"{i}.jpg"), np.ascontiguousarray(color[:, :, ::-1]),
                    [cv2.IMWRITE_JPEG_QUALITY, 95])
        mm = np.clip(np.rint(np.asarray(depth, np.float64) * 1000.0), 0, 65535).astype(np.uint16)
        cv2.imwrite(os.path.join(folder, f"{i}.png"), mm)
        np.savetxt(os.path.join(folder, f"{i}.txt"), np.asarray(pose, np.float64), fmt="%.8f")


def _write_scene(scene: dict, out_dir: str, with_frames: int, frame_seed: int, device) -> dict:
    """Write one scene's files under ``out_dir``; returns its infos entry."""
    name = scene["name"]
    points = np.ascontiguousarray(scene["points"], np.float32)
    points.tofile(os.path.join(out_dir, "points", f"{name}.bin"))
    (np.asarray(scene["instance_mask"], np.int64) + 1).tofile(
        os.path.join(out_dir, "instance_mask", f"{name}.bin"))
    _nyu40(scene).tofile(os.path.join(out_dir, "semantic_mask", f"{name}.bin"))
    if with_frames:
        poses = trajectory(scene, with_frames, seed=frame_seed)
        frames = render_frames(scene, poses, device=device)
        write_posed_images(os.path.join(out_dir, "posed_images", name), frames["color"],
                           frames["depth"], poses)
    return {
        "sample_idx": name,
        "lidar_points": {"num_pts_feats": 6, "lidar_path": f"{name}.bin"},
        "pts_instance_mask_path": f"{name}.bin",
        "pts_semantic_mask_path": f"{name}.bin",
        "axis_align_matrix": np.eye(4).tolist(),
        "instances": [{"bbox_3d": [float(x) for x in box], "bbox_label_3d": int(label)}
                      for box, label in zip(scene["boxes"], scene["labels"])],
        "layout_verts": np.asarray(scene["walls"], np.float64).tolist(),
        "horizontal_quads": np.asarray(scene["horizontal"], np.float64).tolist(),
        "n_quads_eval": int(scene["n_quads_eval"]),
    }


def _make_dirs(out_dir: str) -> None:
    for sub in ("points", "instance_mask", "semantic_mask"):
        os.makedirs(os.path.join(out_dir, sub), exist_ok=True)


def _write_infos(data_list: list, out_dir: str, split: str) -> str:
    infos = {"metainfo": {"categories": {c: i for i, c in enumerate(SCANNET18)}, "dataset": "synthetic",
                          "info_version": "1.1"}, "data_list": data_list}
    path = os.path.join(out_dir, infos_name(split))
    with open(path, "wb") as f:
        pickle.dump(infos, f)
    return path


def write_scannet_tree(scenes: Iterable[dict], out_dir: str, split: str = "train", with_frames: int = 0,
                       frame_seed: int = 0, device="cpu") -> str:
    """Write scenes (from ``generate_scene``) into ``out_dir``; returns the infos pkl path.

    with_frames: number of RGB-D frames per scene rendered along ``trajectory`` (0 = none).
    """
    _make_dirs(out_dir)
    data_list = [_write_scene(scene, out_dir, with_frames, frame_seed, device) for scene in scenes]
    return _write_infos(data_list, out_dir, split)


def _generate_and_write(job) -> dict:
    seed, out_dir, frames, frame_seed, max_points = job
    return _write_scene(generate_scene(seed, max_points=max_points), out_dir, frames, frame_seed, "cpu")


def _generation_process_init():
    """Start of a generating process: one BLAS and one torch thread. Each of ``workers``
    processes would otherwise start a thread pool of the CPU count for the meshes' thin matrix
    products, and the spinning pools compete for the same cores (16 scenes, 2 processes on the
    2-core CPU box: 10.4-10.9 s with one thread each, 11.4-11.5 s without)."""
    import torch
    from threadpoolctl import threadpool_limits
    threadpool_limits(1)
    torch.set_num_threads(1)


def _generate_in_processes(jobs, workers, bar):
    """``_generate_and_write`` over ``jobs`` in ``workers`` spawned processes, results in job order.

    A worker that dies while starting (spawn re-imports the caller's main script: a script read
    from stdin cannot be, one without a ``__main__`` guard recurses) is reported, not waited for.
    """
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor
    from concurrent.futures.process import BrokenProcessPool
    try:
        with ProcessPoolExecutor(workers, mp_context=multiprocessing.get_context("spawn"),
                                 initializer=_generation_process_init) as pool:
            return list(tqdm(pool.map(_generate_and_write, jobs), **bar))
    except BrokenProcessPool as err:
        raise RuntimeError(
            "the processes generating synthetic scenes died while starting; call this from a script "
            "file under `if __name__ == \"__main__\":` (spawned workers re-import it), or pass "
            "workers=1") from err


def ensure_synthetic_tree(root: str, splits: dict, frames: int = 0, max_points: int = 100_000,
                          progress: bool = True, workers: int | None = None) -> str:
    """Generate the trees of ``splits`` = ``{split: (n_scenes, first_seed)}`` under ``root`` unless
    already there (the split's infos pkl lists exactly the scenes those seeds give); returns root.

    Scene i of a split uses seed ``first_seed + i``; give the splits disjoint seed ranges.
    ``workers`` processes generate scenes in parallel (default: the CPU count); the result does
    not depend on it.
    """
    workers = workers or os.cpu_count() or 1
    for split, (n_scenes, first_seed) in splits.items():
        seeds = range(int(first_seed), int(first_seed) + int(n_scenes))
        path = os.path.join(root, infos_name(split))
        if os.path.isfile(path):
            with open(path, "rb") as f:
                names = [item["sample_idx"] for item in pickle.load(f)["data_list"]]
            if names == [scene_name(seed) for seed in seeds]:
                continue
        _make_dirs(root)
        jobs = [(seed, root, frames, int(first_seed), max_points) for seed in seeds]
        bar = dict(total=len(jobs), desc=f"synthetic {split}", unit="scene", disable=not progress)
        if workers > 1 and len(jobs) > 1:
            data_list = _generate_in_processes(jobs, min(workers, len(jobs)), bar)
        else:
            data_list = [_generate_and_write(job) for job in tqdm(jobs, **bar)]
        _write_infos(data_list, root, split)
    return root

"""Images -> coloured point cloud [N,6] (xyz metres, rgb 0-255) with DUSt3R, as TUN3D does.

- ``posed_points``: DUSt3R + global alignment with the given camera poses preset -> the points of
  confidence > 4 of every view -> 2 cm voxel down-sampling (mean of xyz and rgb per voxel). No TSDF.
- ``unposed_points``: DUSt3R + free global alignment -> a metric, gravity-aligned frame -> TSDF
  fusion (2.5 cm voxels, sdf_trunc 0.1 m, depth cut 3 m, pixels of confidence < 4 dropped).
  The frame comes from ``alignment``:
  * ``"gt"`` with ``gt_variant="pose_depth"`` (TUN3D's code): scale = median(gt depth / predicted
    depth) of frame 0, poses re-anchored on GT pose 0; ``gt_variant="two_poses"`` (the paper):
    the Sim(3) that takes the first two predicted poses onto the first two GT poses;
  * ``"auto"``: ``auto_align`` (gravity from the dominant floor plane, yaw from the wall
    directions, floor at z = 0, metric scale from a prior or a user ``scale``).
- ``scene_from_images``: the shared first half (DUSt3R, alignment, clean-up) as numpy arrays.

Frames: at most ``num_frames`` (45) evenly spaced ones, ``np.linspace(0, N-1, 45).astype(int)``.
Output frame: z up, floor at 0 when the poses are (posed / ``gt``: apply ``world_transform``, e.g.
ScanNet's axis_align_matrix, to get there), always for ``auto``.
"""
from __future__ import annotations

import math
import os

import numpy as np
import torch

from .align import GlobalAligner
from .dust3r import DUSt3R, infer_pairs, load_dust3r
from .images import adjust_intrinsics, load_images, make_pairs, resize_depth

__all__ = ["scene_from_images", "posed_points", "unposed_points", "auto_align",
           "gt_alignment"]


def _model(model, device) -> DUSt3R:
    if isinstance(model, DUSt3R):
        return model
    if isinstance(model, (str, os.PathLike)) or model is None:
        return load_dust3r(model, device=device)
    raise TypeError(f"model must be a DUSt3R or a checkpoint path, got {type(model).__name__}")


def _frame_subset(n: int, num_frames: int | None) -> np.ndarray:
    if num_frames is None or n <= num_frames:
        return np.arange(n)
    from .rgbd import select_frames
    return select_frames(n, num_frames)


def _c2w_array(cam2world, n: int, name: str) -> np.ndarray:
    c2w = np.asarray(cam2world, dtype=np.float64)
    if c2w.shape != (n, 4, 4) or not np.isfinite(c2w).all():
        raise ValueError(f"{name} must be finite [{n},4,4], got shape {c2w.shape}")
    return c2w


def scene_from_images(images, model, cam2world=None, intrinsics=None, scene_graph="complete",
                      num_frames: int | None = 45, batch_size: int = 8, device=None,
                      size: int = 512, niter: int = 300, schedule: str = "linear",
                      lr: float = 0.01, min_conf_thr: float = 3.0, clean: bool = True) -> dict:
    """DUSt3R on the images, global alignment (poses / intrinsics preset when given), clean-up.

    images: paths or uint8 [H,W,3] RGB arrays (one size). cam2world: [N,4,4] (OpenCV camera) or
    None. intrinsics: [N,3,3] or [3,3] of the ORIGINAL images or None (then focals are optimised
    and the principal point is the image centre, as in TUN3D). model: a ``DUSt3R`` or a checkpoint
    path. Returns numpy: ``rgb`` uint8 [F,h,w,3], ``pts3d`` [F,h,w,3], ``depth`` [F,h,w], ``conf``
    [F,h,w] (after the visibility clean-up when ``clean``), ``cam2world`` [F,4,4], ``K`` [F,3,3],
    ``frames`` (indices of the used images), ``plans`` (preprocessing, see images.Preprocess).
    """
    images = list(images)
    idx = _frame_subset(len(images), num_frames)
    device = torch.device(device) if device is not None else torch.device(
        "cuda" if torch.cuda.is_available() else "cpu")
    net = _model(model, device)
    data = load_images([images[i] for i in idx], size=size)
    pairs = make_pairs(len(idx), scene_graph, symmetrize=True)
    pred = infer_pairs(net, data["img"], pairs, batch_size=batch_size, device=device)
    if net is not model:  # loaded here from a path: free its weights (2.3 GB) before the alignment
        del net
        if device.type == "cuda":
            torch.cuda.empty_cache()
    ga = GlobalAligner(pred, n_images=len(idx), min_conf_thr=min_conf_thr)
    if cam2world is not None:
        ga.preset_poses(_c2w_array(cam2world, len(images), "cam2world")[idx])
    if intrinsics is not None:
        K = np.asarray(intrinsics, dtype=np.float64)
        K = np.broadcast_to(K, (len(images), 3, 3))[idx] if K.shape == (3, 3) else K[idx]
        Ks = np.stack([adjust_intrinsics(k, p) for k, p in zip(K, data["plans"])])
        ga.preset_focals((Ks[:, 0, 0] + Ks[:, 1, 1]) / 2)
        ga.preset_principal_points(Ks[:, :2, 2])
    ga.init_mst()
    if niter > 0:
        ga.optimize(niter=niter, lr=lr, schedule=schedule)
    with torch.no_grad():
        conf = ga.clean_pointcloud() if clean else ga.im_conf
        out = {"pts3d": ga.pts3d(), "depth": ga.depthmaps(), "conf": conf,
               "cam2world": ga.cam2world(), "K": ga.intrinsics()}
    out = {k: v.detach().cpu().numpy() for k, v in out.items()}
    out.update(rgb=data["rgb"], frames=idx, plans=data["plans"])
    return out


def _apply(T: np.ndarray, xyz: np.ndarray) -> np.ndarray:
    return xyz @ T[:3, :3].T + T[:3, 3]


def posed_points(images, cam2world, model, intrinsics=None, conf_thr: float = 4.0,
                 voxel_size: float = 0.02, world_transform=None, **kwargs) -> np.ndarray:
    """TUN3D's posed mode -> float32 [M,6] points (xyz in the poses' world, then
    ``world_transform`` [4,4] if given; rgb 0-255). ``kwargs`` go to ``scene_from_images``."""
    import kernels

    scene = scene_from_images(images, model, cam2world=cam2world, intrinsics=intrinsics, **kwargs)
    keep = scene["conf"] > conf_thr
    xyz = scene["pts3d"][keep].astype(np.float64)
    if world_transform is not None:
        xyz = _apply(_c2w_array(np.asarray(world_transform)[None], 1, "world_transform")[0], xyz)
    pts = np.concatenate([xyz, scene["rgb"][keep].astype(np.float64)], 1).astype(np.float32)
    if voxel_size is None or len(pts) == 0:
        return pts
    t = torch.from_numpy(pts)
    _, feats, _ = kernels.voxelize(t[:, :3], voxel_size, features=t, reduce="mean")
    return feats.numpy().astype(np.float32)


def gt_alignment(scene: dict, gt_cam2world, gt_depth0=None, variant: str = "pose_depth"):
    """The metric frame from ground truth: (scale s, cam2world [F,4,4] float64) for the scene's
    frames; depth of frame k in metres is ``s * scene["depth"][k]``.

    ``pose_depth`` (TUN3D's code): s = median(gt_depth0 / depth_0) over pixels valid in both
    (gt_depth0: metres [H,W] of the ORIGINAL first used frame, 0 = invalid); pose_k =
    gt_pose_0 @ (inv(P_0) @ P_k with its translation times s). ``two_poses`` (the paper): the
    Sim(3) taking predicted poses 0 and 1 onto GT poses 0 and 1 (``gt_cam2world`` holds the GT
    poses of all input images; the used frames are picked by ``scene["frames"]``).
    """
    from .align import align_poses

    P = scene["cam2world"].astype(np.float64)
    gt = np.asarray(gt_cam2world, np.float64)
    if gt.ndim != 3 or gt.shape[1:] != (4, 4):
        raise ValueError(f"gt_cam2world must be [N,4,4], got {gt.shape}")
    gt = gt[scene["frames"]]
    if variant == "pose_depth":
        if gt_depth0 is None:
            raise ValueError("variant 'pose_depth' needs gt_depth0 (metres, frame 0)")
        d_gt = resize_depth(gt_depth0, scene["plans"][0])
        d = scene["depth"][0]
        ok = (d_gt > 0) & np.isfinite(d_gt) & (d > 0)
        if not ok.any():
            raise ValueError("gt_depth0 has no valid pixel")
        s = float(np.median(d_gt[ok] / d[ok]))
        rel = np.linalg.inv(P[0]) @ P
        rel[:, :3, 3] *= s
        return s, gt[0] @ rel
    if variant == "two_poses":
        s, R, T = (v.numpy() for v in align_poses(torch.from_numpy(P[:2]), torch.from_numpy(gt[:2])))
        out = P.copy()
        out[:, :3, :3] = R @ P[:, :3, :3]
        out[:, :3, 3] = s * P[:, :3, 3] @ R.T + T
        return float(s), out
    raise ValueError(f"variant must be 'pose_depth' or 'two_poses', got {variant!r}")


# ----------------------------------------------------------------------------------------------
# automatic gravity / Manhattan / floor / scale alignment
# ----------------------------------------------------------------------------------------------
def _normals(xyz: np.ndarray, k: int = 12):
    """Unit normals [N,3] and planarity (smallest / total eigenvalue) [N] from k neighbours."""
    from scipy.spatial import cKDTree

    _, nb = cKDTree(xyz).query(xyz, k=min(k, len(xyz)))
    q = xyz[nb] - xyz[nb].mean(1, keepdims=True)
    cov = np.einsum("nki,nkj->nij", q, q)
    val, vec = np.linalg.eigh(cov)
    return vec[:, :, 0], val[:, 0] / np.maximum(val.sum(1), 1e-30)


def _dominant_axis(n: np.ndarray, candidates: np.ndarray, cos_tol: float) -> np.ndarray:
    """The axis (sign-free) shared by most normals, refined by the principal direction."""
    score = (np.abs(n @ candidates.T) > cos_tol).sum(0)
    d = candidates[np.argmax(score)]
    for _ in range(3):
        inl = n[np.abs(n @ d) > cos_tol]
        d = np.linalg.eigh(inl.T @ inl)[1][:, -1]
    return d


def _rot_to_z(d: np.ndarray) -> np.ndarray:
    """Smallest rotation taking the unit vector d to +z."""
    z = np.array([0.0, 0, 1])
    v, c = np.cross(d, z), float(d @ z)
    if np.linalg.norm(v) < 1e-12:
        return np.eye(3) if c > 0 else np.diag([1.0, -1, -1])
    vx = np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]])
    return np.eye(3) + vx + vx @ vx / (1 + c)


def _height_peaks(h: np.ndarray, bin_w: float, frac: float = 0.2) -> list:
    """Heights of histogram peaks holding >= frac of the largest one, ascending, each refined as
    the median of its +-1 bin neighbourhood."""
    if len(h) == 0:
        return []
    edges = np.arange(h.min() - bin_w, h.max() + 2 * bin_w, bin_w)
    cnt, edges = np.histogram(h, edges)
    peaks = []
    for b in range(len(cnt)):
        left = cnt[b - 1] if b > 0 else -1
        right = cnt[b + 1] if b + 1 < len(cnt) else -1
        if cnt[b] >= frac * cnt.max() and cnt[b] >= left and cnt[b] > right:
            lo, hi = edges[max(b - 1, 0)], edges[min(b + 2, len(edges) - 1)]
            peaks.append(float(np.median(h[(h >= lo) & (h < hi)])))
    return peaks


def auto_align(xyz, cam2world=None, scale: float | None = None,
               scale_prior: str = "camera_height", camera_height: float = 1.5,
               ceiling_height: float = 2.7, up_hint=None, max_points: int = 60000,
               seed: int = 0):
    """Similarity [4,4] (float64) taking a room cloud to z up, walls along x/y, floor at z = 0,
    metric scale; and an info dict (up, yaw, floor, ceiling, scale).

    xyz: [N,3] points (any frame, any scale). cam2world: optional [F,4,4] OpenCV cameras of the
    cloud: their mean "up" (-y axis) picks the vertical among the dominant plane directions and its
    sign, and their height gives the scale prior. Without cameras, the vertical is the normal
    direction shared by most planar points (or the one nearest ``up_hint``), pointing away from
    the side where most points lie (furniture stands on the floor).
    Method: normals from 12 neighbours; vertical = dominant planar-normal axis; yaw = circular
    mean of 4x the wall-normal angles; floor = lowest well-supported height of upward-facing
    points (below every camera); scale: ``scale`` if given, else ``camera_height`` / median camera
    height above the floor (``scale_prior="camera_height"``, default 1.5 m), or
    ``ceiling_height`` / (ceiling - floor) (``"ceiling_height"``, default 2.7 m), or 1 (``"none"``).
    """
    xyz = np.asarray(xyz, np.float64)[:, :3]
    if xyz.ndim != 2 or len(xyz) < 100 or not np.isfinite(xyz).all():
        raise ValueError(f"auto_align needs >= 100 finite points [N,3], got {xyz.shape}")
    if scale_prior not in ("camera_height", "ceiling_height", "none"):
        raise ValueError(f"scale_prior must be camera_height, ceiling_height or none, "
                         f"got {scale_prior!r}")
    rng = np.random.default_rng(seed)
    if len(xyz) > max_points:
        xyz = xyz[rng.choice(len(xyz), max_points, replace=False)]
    cams = None if cam2world is None else np.asarray(cam2world, np.float64).reshape(-1, 4, 4)
    hint = None
    if up_hint is not None:
        hint = np.asarray(up_hint, np.float64)
    elif cams is not None:
        hint = -cams[:, :3, 1].mean(0)
    if hint is not None:
        hint = hint / np.linalg.norm(hint)

    n, planarity = _normals(xyz)
    flat = planarity < 0.02
    nf = n[flat] if flat.sum() >= 50 else n
    cand = nf[rng.choice(len(nf), min(300, len(nf)), replace=False)]
    cos10 = math.cos(math.radians(10))
    if hint is not None:
        near = np.abs(cand @ hint) > math.cos(math.radians(35))
        if near.any():
            cand = cand[near]
    up = _dominant_axis(nf, cand, cos10)
    if hint is not None:
        up = up if up @ hint > 0 else -up
    else:
        h = xyz @ up
        lo, hi = np.percentile(h, [1, 99])
        up = up if np.median(h) < (lo + hi) / 2 else -up
    R = _rot_to_z(up)

    # yaw: walls (near-horizontal normals) to the x / y axes
    nr = nf @ R.T
    walls = np.abs(nr[:, 2]) < math.sin(math.radians(10))
    yaw = 0.0
    if walls.sum() >= 10:
        th = np.arctan2(nr[walls, 1], nr[walls, 0])
        yaw = float(np.angle(np.exp(4j * th).sum()) / 4)
    c, s_ = math.cos(-yaw), math.sin(-yaw)
    R = np.array([[c, -s_, 0], [s_, c, 0], [0, 0, 1]]) @ R

    # floor (and ceiling) heights from upward-facing planar points
    p = xyz @ R.T
    nz = (n[flat] @ R.T)[:, 2] if flat.sum() >= 50 else (n @ R.T)[:, 2]
    ph = (p[flat] if flat.sum() >= 50 else p)[np.abs(nz) > cos10, 2]
    extent = float(np.ptp(p[:, 2]))
    cam_h = None if cams is None else (cams[:, :3, 3] @ R.T)[:, 2]
    peaks = _height_peaks(ph, extent / 100)
    if cam_h is not None:
        below = [q for q in peaks if q < cam_h.min()]
        peaks = below + [q for q in peaks if q > cam_h.max()]
        floor = below[0] if below else float(np.percentile(p[:, 2], 1))
    else:
        floor = peaks[0] if peaks else float(np.percentile(p[:, 2], 1))
    upper = [q for q in peaks if q > floor + 0.5 * extent]
    ceiling = upper[-1] if upper else None

    if scale is not None:
        s = float(scale)
    elif scale_prior == "camera_height":
        if cam_h is None:
            raise ValueError("scale_prior='camera_height' needs cam2world (or pass scale=)")
        s = camera_height / float(np.median(cam_h - floor))
    elif scale_prior == "ceiling_height":
        if ceiling is None:
            raise ValueError("no ceiling plane found for scale_prior='ceiling_height' "
                             "(pass scale= or use camera_height)")
        s = ceiling_height / (ceiling - floor)
    else:
        s = 1.0
    if not (math.isfinite(s) and s > 0):
        raise ValueError(f"invalid scale {s} (cameras below the floor?)")
    T = np.eye(4)
    T[:3, :3] = s * R
    T[2, 3] = -s * floor
    info = {"up": up, "yaw": yaw, "floor": floor, "ceiling": ceiling, "scale": s}
    return T, info


def unposed_points(images, model, alignment: str = "auto", gt_cam2world=None, gt_depth0=None,
                   gt_variant: str = "pose_depth", world_transform=None, scale: float | None = None,
                   scale_prior: str = "camera_height", camera_height: float = 1.5,
                   ceiling_height: float = 2.7, conf_thr: float = 4.0, voxel_size: float = 0.025,
                   sdf_trunc: float = 0.1, depth_trunc: float = 3.0, tsdf_device=None,
                   return_cameras: bool = False, **kwargs):
    """TUN3D's unposed mode -> float32 [M,6] points (TSDF surface, rgb 0-255).

    alignment ``"gt"``: see ``gt_alignment`` (``gt_cam2world`` [N,4,4] for all input images,
    ``gt_depth0`` for ``pose_depth``); the result is in the GT world, then ``world_transform``.
    alignment ``"auto"``: ``auto_align`` on the confident DUSt3R points and cameras; the result is
    z up, floor at 0, scaled by ``scale`` or the prior. TSDF at the network resolution (TUN3D
    resizes depth back to the original size first; at 2.5 cm voxels this changes nothing material).
    ``return_cameras``: also return the used frames' cam2world [F,4,4] in the output frame.
    ``kwargs`` go to ``scene_from_images``.
    """
    from .rgbd import RGBDFrame, fuse_rgbd

    scene = scene_from_images(images, model, **kwargs)
    c2w = scene["cam2world"].astype(np.float64)
    if alignment == "gt":
        if gt_cam2world is None:
            raise ValueError("alignment='gt' needs gt_cam2world")
        s, poses = gt_alignment(scene, gt_cam2world, gt_depth0, gt_variant)
        post = world_transform
    elif alignment == "auto":
        keep = scene["conf"] > conf_thr
        T, _ = auto_align(scene["pts3d"][keep], c2w, scale=scale, scale_prior=scale_prior,
                          camera_height=camera_height, ceiling_height=ceiling_height)
        s = float(np.cbrt(np.linalg.det(T[:3, :3])))
        poses = c2w.copy()
        poses[:, :3, :3] = T[:3, :3] @ c2w[:, :3, :3] / s
        poses[:, :3, 3] = _apply(T, c2w[:, :3, 3])
        post = None
    else:
        raise ValueError(f"alignment must be 'gt' or 'auto', got {alignment!r}")
    frames = []
    for k in range(len(poses)):
        depth = (s * scene["depth"][k]).astype(np.float32)
        depth[scene["conf"][k] < conf_thr] = 0
        frames.append(RGBDFrame(depth, scene["rgb"][k], scene["K"][k].astype(np.float64),
                                poses[k]))
    device = tsdf_device if tsdf_device is not None else (
        "cuda" if torch.cuda.is_available() else "cpu")
    pts = fuse_rgbd(frames, voxel_size, sdf_trunc, depth_trunc, device=device, axis_align=post)
    if not return_cameras:
        return pts
    if post is not None:
        poses = np.asarray(post, np.float64) @ poses
    return pts, poses

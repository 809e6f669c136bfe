"""Global alignment of pairwise DUSt3R pointmaps into one scene (DUSt3R's PointCloudOptimizer).

Unknowns, per image i (all images share one size H x W): a log-depth map, a camera-to-world pose
(unit quaternion xyzw + translation stored as sign(t)*log1p(|t|)), a focal stored as
``focal_break * log f``, and a principal point ``(W/2, H/2) + 10 * offset`` (fixed unless
``optimize_pp``). Per directed pair e = (i, j): a similarity (quaternion, translation, log scale)
mapping the pair's frame (camera i) to the world. The loss is

    sum_e sum_px  w_i |X_i - P_e pred_i|  +  w_j |X_j - P_e pred_j|      (divided by the pixel count)

where X_k are the points back-projected from image k's depth, focal and pose, |.| is the Euclidean
norm and w = log(conf) (conf >= 1). With fewer than two known poses the pair scales are normalised
(their geometric mean is ``base_scale``), which fixes the scale gauge.

``init_mst`` places images along the maximum spanning tree of pair scores mean(conf_i)*mean(conf_j)
with confidence-weighted Procrustes (Umeyama) fits, reads each camera's pose from the pair where it is
the first view, estimates focals from the pointmaps (Weiszfeld) and, with >= 2 known poses, moves
everything onto them by a Sim(3) fit. ``optimize`` runs Adam(betas=(0.9, 0.9)) with a linear or cosine
learning-rate schedule from ``lr`` to 1e-6. Pure torch; CPU or CUDA.
"""
from __future__ import annotations

import math

import numpy as np
import torch
from torch import nn

__all__ = ["GlobalAligner", "procrustes", "align_poses", "estimate_focal", "quat_to_rotmat",
           "rotmat_to_quat", "global_align"]


# ----------------------------------------------------------------------------------------------
# small geometry helpers
# ----------------------------------------------------------------------------------------------
def quat_to_rotmat(q: torch.Tensor) -> torch.Tensor:
    """Quaternions [...,4] (x, y, z, w; normalised here) -> rotation matrices [...,3,3]."""
    q = q / q.norm(dim=-1, keepdim=True)
    x, y, z, w = q.unbind(-1)
    return torch.stack([
        1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w),
        2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w),
        2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        dim=-1).reshape(q.shape[:-1] + (3, 3))


def rotmat_to_quat(R: torch.Tensor) -> torch.Tensor:
    """Rotation matrices [...,3,3] -> unit quaternions [...,4] (x, y, z, w), w >= 0."""
    m = R.reshape(-1, 3, 3)
    tr = m[:, 0, 0] + m[:, 1, 1] + m[:, 2, 2]
    # four candidate forms (w, x, y, z largest); pick the best conditioned per matrix
    cand = torch.stack([
        torch.stack([m[:, 2, 1] - m[:, 1, 2], m[:, 0, 2] - m[:, 2, 0], m[:, 1, 0] - m[:, 0, 1],
                     1 + tr], -1),
        torch.stack([1 + 2 * m[:, 0, 0] - tr, m[:, 0, 1] + m[:, 1, 0], m[:, 0, 2] + m[:, 2, 0],
                     m[:, 2, 1] - m[:, 1, 2]], -1),
        torch.stack([m[:, 0, 1] + m[:, 1, 0], 1 + 2 * m[:, 1, 1] - tr, m[:, 1, 2] + m[:, 2, 1],
                     m[:, 0, 2] - m[:, 2, 0]], -1),
        torch.stack([m[:, 0, 2] + m[:, 2, 0], m[:, 1, 2] + m[:, 2, 1], 1 + 2 * m[:, 2, 2] - tr,
                     m[:, 1, 0] - m[:, 0, 1]], -1)], 1)  # [B,4,4]
    diag = torch.stack([tr, m[:, 0, 0], m[:, 1, 1], m[:, 2, 2]], -1)
    best = diag.argmax(-1)
    q = cand[torch.arange(len(m)), best]
    q = q / q.norm(dim=-1, keepdim=True)
    q = torch.where(q[:, 3:] < 0, -q, q)
    return q.reshape(R.shape[:-2] + (4,))


def _signed_log1p(x):
    return torch.sign(x) * torch.log1p(x.abs())


def _signed_expm1(x):
    return torch.sign(x) * torch.expm1(x.abs())


def _to44(R: torch.Tensor, T: torch.Tensor) -> torch.Tensor:
    out = torch.zeros(R.shape[:-2] + (4, 4), dtype=R.dtype, device=R.device)
    out[..., :3, :3] = R
    out[..., :3, 3] = T
    out[..., 3, 3] = 1
    return out


def procrustes(src: torch.Tensor, dst: torch.Tensor, weights: torch.Tensor | None = None,
               with_scale: bool = True, batched: bool = False):
    """Weighted similarity (s, R, T) minimising sum w |dst - (s R src + T)|^2 (Umeyama).

    src, dst: [...,3] points (all leading dims flattened), weights: [...] or None. With
    ``batched``, the first dim indexes independent problems: src/dst [B,...,3], weights [B,...].
    Computed in float64; returns s [] / [B], R [3,3] / [B,3,3], T [3] / [B,3] in src's dtype.
    """
    b = src.shape[0] if batched else 1
    x = src.reshape(b, -1, 3).double()
    y = dst.reshape(b, -1, 3).double()
    w = torch.ones(x.shape[:2], dtype=torch.float64, device=x.device) if weights is None \
        else weights.reshape(b, -1).double()
    if x.shape != y.shape or w.shape != x.shape[:2]:
        raise ValueError(f"procrustes: source {tuple(src.shape)}, target {tuple(dst.shape)}, "
                         f"weights {None if weights is None else tuple(weights.shape)}")
    w = w / w.sum(1, keepdim=True).clamp(min=1e-300)
    mx, my = (w[..., None] * x).sum(1), (w[..., None] * y).sum(1)  # [b,3]
    xc, yc = x - mx[:, None], y - my[:, None]
    cov = (yc * w[..., None]).transpose(1, 2) @ xc  # [b,3,3] = sum w y x^T
    U, S, Vh = torch.linalg.svd(cov)
    d = torch.ones(b, 3, dtype=torch.float64, device=x.device)
    sign = torch.sign(torch.det(U @ Vh))
    d[:, 2] = torch.where(sign == 0, torch.ones_like(sign), sign)
    R = U @ torch.diag_embed(d) @ Vh
    if with_scale:
        var = (w * (xc * xc).sum(-1)).sum(1)
        s = (S * d).sum(1) / var.clamp(min=1e-300)
    else:
        s = torch.ones(b, dtype=torch.float64, device=x.device)
    T = my - s[:, None] * (R @ mx[..., None])[..., 0]
    dt = src.dtype
    if not batched:
        s, R, T = s[0], R[0], T[0]
    return s.to(dt), R.to(dt), T.to(dt)


def align_poses(src_c2w: torch.Tensor, dst_c2w: torch.Tensor):
    """Sim(3) (s, R, T) taking camera poses ``src`` [K,4,4] onto ``dst`` [K,4,4] (K >= 1).

    Fits the camera centres plus, per camera, one point along each camera axis at the median
    centre distance (so orientation counts as much as position; with K = 2, DUSt3R's 1/100 offset
    along the optical axis alone leaves the roll about the baseline nearly free). With K = 1 the
    scale is 1.
    """
    if len(src_c2w) < 1 or len(src_c2w) != len(dst_c2w):
        raise ValueError(f"align_poses needs >= 1 matching poses, got {len(src_c2w)}, "
                         f"{len(dst_c2w)}")

    def pts(c2w):
        c = c2w[:, :3, 3]
        if len(c) > 1:
            iu = torch.triu_indices(len(c), len(c), offset=1)
            eps = torch.cdist(c.double(), c.double())[iu[0], iu[1]].median().to(c.dtype)
        else:
            eps = 1.0
        axes = c2w[:, :3, :3].transpose(1, 2)  # rows: camera x, y, z axes in the world
        return torch.cat([c, (c[:, None] + eps * axes).reshape(-1, 3)])

    return procrustes(pts(src_c2w), pts(dst_c2w), with_scale=len(src_c2w) > 1)


def _pixel_grid(h: int, w: int, device, dtype=torch.float32) -> torch.Tensor:
    """Pixel coordinates (u, v) [H,W,2], pixel centres at integers."""
    v, u = torch.meshgrid(torch.arange(h, device=device, dtype=dtype),
                          torch.arange(w, device=device, dtype=dtype), indexing="ij")
    return torch.stack([u, v], dim=-1)


def estimate_focal(pts_cam: torch.Tensor, pp: torch.Tensor, iters: int = 10) -> torch.Tensor:
    """Focal (pixels) of a camera-frame pointmap [H,W,3] with principal point ``pp`` [2]: the f
    minimising sum |(u,v) - pp - f (x/z, y/z)| by iteratively reweighted least squares."""
    h, w = pts_cam.shape[:2]
    pix = (_pixel_grid(h, w, pts_cam.device, torch.float64) - pp.double()).reshape(-1, 2)
    p = pts_cam.reshape(-1, 3).double()
    ok = p[:, 2] > 0
    xy = p[ok, :2] / p[ok, 2:]
    pix = pix[ok]
    dxp = (xy * pix).sum(-1)
    dxx = (xy * xy).sum(-1)
    f = dxp.mean() / dxx.mean()
    for _ in range(iters):
        wgt = 1.0 / (pix - f * xy).norm(dim=-1).clamp(min=1e-8)
        f = (wgt * dxp).mean() / (wgt * dxx).mean()
    return f.to(pts_cam.dtype)


_CONF_TRF = {"log": torch.log, "sqrt": torch.sqrt, "m1": lambda c: c - 1, "id": lambda c: c}


# ----------------------------------------------------------------------------------------------
# the optimiser
# ----------------------------------------------------------------------------------------------
class GlobalAligner(nn.Module):
    """Global alignment of the output of ``infer_pairs`` (see the module docstring).

    pred: dict with ``pairs`` [P,2], ``pts3d_1``/``pts3d_2`` [P,H,W,3], ``conf_1``/``conf_2`` [P,H,W]
    (view j's points are in camera i's frame). Tensors stay on their device.
    """

    def __init__(self, pred: dict, n_images: int | None = None, min_conf_thr: float = 3.0,
                 conf: str = "log", base_scale: float = 0.5, focal_break: float = 20.0,
                 optimize_pp: bool = False):
        super().__init__()
        pairs = torch.as_tensor(pred["pairs"], dtype=torch.int64).cpu()
        p1, p2 = pred["pts3d_1"], pred["pts3d_2"]
        if p1.ndim != 4 or p1.shape[-1] != 3 or p1.shape != p2.shape or len(p1) != len(pairs):
            raise ValueError("pred must hold pts3d_1/pts3d_2 [P,H,W,3] for P pairs")
        if conf not in _CONF_TRF:
            raise ValueError(f"conf must be one of {sorted(_CONF_TRF)}, got {conf!r}")
        n = int(pairs.max()) + 1 if n_images is None else int(n_images)
        seen = torch.zeros(n, dtype=torch.bool)
        seen[pairs.flatten()] = True
        if not seen.all():
            raise ValueError(f"images {torch.nonzero(~seen).flatten().tolist()} are in no pair")
        dev = p1.device
        _, h, w, _ = p1.shape
        self.n, self.hw, self.edges = n, (h, w), pairs
        self.min_conf_thr, self.base_scale, self.focal_break = min_conf_thr, base_scale, focal_break
        self.register_buffer("pred_i", p1.float(), persistent=False)
        self.register_buffer("pred_j", p2.float(), persistent=False)
        self.register_buffer("conf_i", pred["conf_1"].float(), persistent=False)
        self.register_buffer("conf_j", pred["conf_2"].float(), persistent=False)
        ei, ej = pairs[:, 0].to(dev), pairs[:, 1].to(dev)
        self.register_buffer("ei", ei, persistent=False)
        self.register_buffer("ej", ej, persistent=False)
        trf = _CONF_TRF[conf]
        self.register_buffer("w_i", trf(self.conf_i), persistent=False)
        self.register_buffer("w_j", trf(self.conf_j), persistent=False)
        # per-image confidence: the max over every pair the image is in
        im_conf = torch.zeros(n, h * w, device=dev)
        for idx, c in ((ei, self.conf_i), (ej, self.conf_j)):
            im_conf.scatter_reduce_(0, idx[:, None].expand(-1, h * w), c.reshape(-1, h * w), "amax")
        im_conf = im_conf.view(n, h, w)
        self.register_buffer("im_conf", im_conf, persistent=False)

        self.depth_log = nn.Parameter(torch.full((n, h, w), -3.0, device=dev))
        self.quat = nn.Parameter(torch.tensor([0.0, 0, 0, 1], device=dev).repeat(n, 1))
        self.trans = nn.Parameter(torch.zeros(n, 3, device=dev))
        self.focal_log = nn.Parameter(torch.full((n,), focal_break * math.log(max(h, w)),
                                                 device=dev))
        self.pp_off = nn.Parameter(torch.zeros(n, 2, device=dev), requires_grad=optimize_pp)
        p = len(pairs)
        self.pw_quat = nn.Parameter(torch.tensor([0.0, 0, 0, 1], device=dev).repeat(p, 1))
        self.pw_trans = nn.Parameter(torch.zeros(p, 3, device=dev))
        self.pw_logscale = nn.Parameter(torch.zeros(p, device=dev))
        for name, shape in (("pose", (4, 4)), ("focal", ()), ("pp", (2,))):
            self.register_buffer(f"known_{name}", torch.zeros(n, dtype=torch.bool, device=dev))
            self.register_buffer(f"fixed_{name}", torch.zeros((n,) + shape, device=dev))
        self.register_buffer("grid", _pixel_grid(h, w, dev), persistent=False)

    # -- presets -------------------------------------------------------------------------------
    def _mask(self, mask, count: int) -> torch.Tensor:
        idx = torch.arange(self.n) if mask is None else torch.as_tensor(mask)
        if idx.dtype == torch.bool:
            if idx.shape != (self.n,):
                raise ValueError(f"mask must have {self.n} entries, got {tuple(idx.shape)}")
            idx = torch.nonzero(idx).flatten()
        idx = idx.long().flatten()
        if len(idx) != count:
            raise ValueError(f"{count} values for {len(idx)} selected images")
        if len(idx) and (idx.min() < 0 or idx.max() >= self.n):
            raise ValueError(f"image indices must be in [0, {self.n})")
        return idx.to(self.quat.device)

    def preset_poses(self, cam2world, mask=None) -> None:
        """Fix camera-to-world poses [K,4,4] of the images in ``mask`` (bool [N] or indices;
        None = all). Fixed values are used as given and never optimised."""
        c2w = torch.as_tensor(np.asarray(cam2world), dtype=torch.float32).reshape(-1, 4, 4)
        if not torch.isfinite(c2w).all():
            raise ValueError("preset poses must be finite")
        R = c2w[:, :3, :3]
        if (R.transpose(1, 2) @ R - torch.eye(3)).abs().max() > 1e-3:
            raise ValueError("preset poses must be rigid (orthonormal rotation, no scale)")
        idx = self._mask(mask, len(c2w))
        self.fixed_pose[idx] = c2w.to(self.fixed_pose.device)
        self.known_pose[idx] = True

    def preset_focals(self, focals, mask=None) -> None:
        """Fix focals (pixels, at the network resolution) [K] of the images in ``mask``."""
        f = torch.as_tensor(np.asarray(focals), dtype=torch.float32).reshape(-1)
        if not (torch.isfinite(f).all() and (f > 0).all()):
            raise ValueError("preset focals must be finite and > 0")
        idx = self._mask(mask, len(f))
        self.fixed_focal[idx] = f.to(self.fixed_focal.device)
        self.known_focal[idx] = True

    def preset_principal_points(self, pp, mask=None) -> None:
        """Fix principal points (pixels) [K,2] of the images in ``mask``."""
        pp = torch.as_tensor(np.asarray(pp), dtype=torch.float32).reshape(-1, 2)
        if not torch.isfinite(pp).all():
            raise ValueError("preset principal points must be finite")
        idx = self._mask(mask, len(pp))
        self.fixed_pp[idx] = pp.to(self.fixed_pp.device)
        self.known_pp[idx] = True

    # -- current estimates ---------------------------------------------------------------------
    def focals(self) -> torch.Tensor:
        """Focals [N] in pixels."""
        return torch.where(self.known_focal, self.fixed_focal,
                           (self.focal_log / self.focal_break).exp())

    def principal_points(self) -> torch.Tensor:
        """Principal points [N,2] (u, v) in pixels."""
        h, w = self.hw
        free = torch.tensor([w / 2, h / 2], device=self.pp_off.device) + 10 * self.pp_off
        return torch.where(self.known_pp[:, None], self.fixed_pp, free)

    def intrinsics(self) -> torch.Tensor:
        """K [N,3,3]."""
        K = torch.zeros(self.n, 3, 3, device=self.quat.device)
        f, pp = self.focals(), self.principal_points()
        K[:, 0, 0], K[:, 1, 1], K[:, :2, 2], K[:, 2, 2] = f, f, pp, 1
        return K

    def cam2world(self) -> torch.Tensor:
        """Camera-to-world poses [N,4,4] (OpenCV camera: x right, y down, z forward)."""
        free = _to44(quat_to_rotmat(self.quat), _signed_expm1(self.trans))
        return torch.where(self.known_pose[:, None, None], self.fixed_pose, free)

    def depthmaps(self) -> torch.Tensor:
        """Depth (z in the camera frame) [N,H,W]."""
        return self.depth_log.exp()

    @property
    def norm_pw_scale(self) -> bool:
        return int(self.known_pose.sum()) <= 1

    def pw_poses(self):
        """Pair-to-world similarities: (sR [P,3,3], T [P,3])."""
        scale = self.pw_logscale.exp()
        if self.norm_pw_scale:
            scale = scale * (math.log(self.base_scale) - self.pw_logscale.mean()).exp()
        R = quat_to_rotmat(self.pw_quat) * scale[:, None, None]
        return R, _signed_expm1(self.pw_trans) * scale[:, None]

    def pts3d(self) -> torch.Tensor:
        """World points [N,H,W,3] back-projected from depth, intrinsics and poses."""
        f, pp = self.focals(), self.principal_points()
        d = self.depthmaps()[..., None]
        xy = (self.grid[None] - pp[:, None, None, :]) / f[:, None, None, None]
        cam = torch.cat([xy * d, d], dim=-1)
        c2w = self.cam2world()
        return torch.einsum("nij,nhwj->nhwi", c2w[:, :3, :3], cam) + c2w[:, None, None, :3, 3]

    def _pair_loss(self, X, R, T, sl: slice) -> torch.Tensor:
        """Loss terms of the pairs in ``sl`` (normalised by the pixel count of all pairs)."""
        area = self.pred_i.shape[0] * self.hw[0] * self.hw[1]
        R, T = R[sl], T[sl][:, None, None]
        ai = torch.einsum("pij,phwj->phwi", R, self.pred_i[sl]) + T
        aj = torch.einsum("pij,phwj->phwi", R, self.pred_j[sl]) + T
        li = ((X[self.ei[sl]] - ai).norm(dim=-1) * self.w_i[sl]).sum()
        lj = ((X[self.ej[sl]] - aj).norm(dim=-1) * self.w_j[sl]).sum()
        return (li + lj) / area

    def forward(self) -> torch.Tensor:
        """The alignment loss (scalar)."""
        R, T = self.pw_poses()
        return self._pair_loss(self.pts3d(), R, T, slice(None))

    def backward_loss(self, pair_chunk: int | None = None) -> torch.Tensor:
        """Loss and its gradients (accumulated into ``.grad``), over pairs in chunks of
        ``pair_chunk`` so that peak memory does not grow with the pair count (None: chunks of
        about 2^27 pointmap values, i.e. ~230 pairs at 512x384). Same result as
        ``self().backward()``."""
        P = self.pred_i.shape[0]
        if pair_chunk is None:
            pair_chunk = max(1, 2**27 // (3 * self.hw[0] * self.hw[1]))
        R, T = self.pw_poses()
        X = self.pts3d()
        if pair_chunk >= P:
            loss = self._pair_loss(X, R, T, slice(None))
            loss.backward()
            return loss.detach()
        leaves = [t.detach().requires_grad_() for t in (X, R, T)]
        loss = torch.zeros((), device=X.device)
        for s in range(0, P, pair_chunk):
            part = self._pair_loss(*leaves, slice(s, s + pair_chunk))
            part.backward()
            loss += part.detach()
        torch.autograd.backward((X, R, T), [t.grad for t in leaves])
        return loss

    # -- initialisation ------------------------------------------------------------------------
    @torch.no_grad()
    def init_mst(self) -> None:
        """Initialise every unknown from the maximum spanning tree of the pair graph."""
        n, edges = self.n, self.edges.tolist()
        score = (self.conf_i.mean(dim=(1, 2)) * self.conf_j.mean(dim=(1, 2))).cpu().tolist()
        order = sorted(range(len(edges)), key=lambda e: -score[e])
        pts: list = [None] * n
        e0 = order[0]
        i0, j0 = edges[e0]
        pts[i0], pts[j0] = self.pred_i[e0].clone(), self.pred_j[e0].clone()
        done = {i0, j0}
        while len(done) < n:  # Prim: the best pair linking a placed and an unplaced image
            e = next((e for e in order if (edges[e][0] in done) != (edges[e][1] in done)), None)
            if e is None:
                raise ValueError(f"the pair graph is not connected: images "
                                 f"{sorted(set(range(n)) - done)} cannot be placed")
            i, j = edges[e]
            if i in done:
                s, R, T = procrustes(self.pred_i[e], pts[i], self.conf_i[e])
                pts[j] = s * self.pred_j[e] @ R.T + T
                done.add(j)
            else:
                s, R, T = procrustes(self.pred_j[e], pts[j], self.conf_j[e])
                pts[i] = s * self.pred_i[e] @ R.T + T
                done.add(i)
        pts = torch.stack(pts)  # [N,H,W,3] in the frame of the first pair's camera

        # each camera from its best pair as first view; focal from that pair's pointmap
        c2w = torch.zeros(n, 4, 4, device=pts.device)
        focal = torch.zeros(n, device=pts.device)
        pp = self.principal_points()
        for k in range(n):
            e = next((e for e in order if edges[e][0] == k), None)
            if e is None:
                raise ValueError(f"image {k} is never the first view of a pair: symmetrize the "
                                 "pairs (make_pairs(..., symmetrize=True))")
            _, R, T = procrustes(self.pred_i[e], pts[k], self.conf_i[e])
            c2w[k] = _to44(R, T)
            focal[k] = estimate_focal(self.pred_i[e], pp[k])

        known = self.known_pose
        if int(known.sum()) >= 2:
            s, R, T = align_poses(c2w[known], self.fixed_pose[known])
            pts = s * pts @ R.T + T
            c2w = _to44(R @ c2w[:, :3, :3], s * c2w[:, :3, 3] @ R.T + T)
        elif int(known.sum()) == 1:
            k = int(torch.nonzero(known))
            trf = self.fixed_pose[k] @ torch.linalg.inv(c2w[k])
            pts = pts @ trf[:3, :3].T + trf[:3, 3]
            c2w = trf @ c2w

        # pair poses; with scale normalisation, rescale the world so that the pair scales have
        # geometric mean base_scale (about the one known camera, if any, else the origin)
        chunk = max(1, 2**24 // (self.hw[0] * self.hw[1]))  # batched fits, bounded memory
        fits = [procrustes(self.pred_i[s:s + chunk], pts[self.ei[s:s + chunk]],
                           self.conf_i[s:s + chunk], batched=True)
                for s in range(0, len(edges), chunk)]
        pw_s, pw_R, pw_T = (torch.cat([f[k] for f in fits]) for k in range(3))
        if self.norm_pw_scale:
            factor = self.base_scale / pw_s.log().mean().exp()
            centre = self.fixed_pose[known][0, :3, 3] if bool(known.any()) else \
                torch.zeros(3, device=pts.device)
            pts = centre + factor * (pts - centre)
            c2w[:, :3, 3] = centre + factor * (c2w[:, :3, 3] - centre)
            pw_s, pw_T = pw_s * factor, centre + factor * (pw_T - centre)
        self.pw_quat.copy_(rotmat_to_quat(pw_R))
        self.pw_trans.copy_(_signed_log1p(pw_T / pw_s[:, None]))
        self.pw_logscale.copy_(pw_s.log())

        self.quat.copy_(rotmat_to_quat(c2w[:, :3, :3]))
        self.trans.copy_(_signed_log1p(c2w[:, :3, 3]))
        self.focal_log.copy_(self.focal_break * focal.clamp(min=1e-3).log())
        cams = self.cam2world()  # known poses where given
        z = torch.einsum("nji,nhwj->nhwi", cams[:, :3, :3], pts - cams[:, None, None, :3, 3])[..., 2]
        pos = z > 0
        fill = torch.stack([z[k][pos[k]].median() if pos[k].any() else z.new_tensor(1.0)
                            for k in range(n)])
        self.depth_log.copy_(torch.where(pos, z, fill[:, None, None]).log())

    # -- optimisation --------------------------------------------------------------------------
    def optimize(self, niter: int = 300, lr: float = 0.01, schedule: str = "linear",
                 lr_min: float = 1e-6, pair_chunk: int | None = None) -> float:
        """Adam(betas=(0.9, 0.9)) for ``niter`` steps; lr goes ``lr`` -> ``lr_min`` (linear or
        cosine in t = step/niter). ``pair_chunk``: see ``backward_loss``. Returns the last loss."""
        if schedule not in ("linear", "cosine"):
            raise ValueError(f"schedule must be 'linear' or 'cosine', got {schedule!r}")
        params = [p for p in self.parameters() if p.requires_grad]
        opt = torch.optim.Adam(params, lr=lr, betas=(0.9, 0.9))
        loss = torch.zeros(())
        for it in range(niter):
            t = it / niter
            if schedule == "linear":
                cur = lr + (lr_min - lr) * t
            else:
                cur = lr_min + (lr - lr_min) * (1 + math.cos(math.pi * t)) / 2
            for g in opt.param_groups:
                g["lr"] = cur
            opt.zero_grad()
            loss = self.backward_loss(pair_chunk)
            opt.step()
        return float(loss.detach())

    def masks(self, conf: torch.Tensor | None = None) -> torch.Tensor:
        """Confident pixels [N,H,W]: ``conf`` (default ``im_conf``) > ``min_conf_thr``."""
        return (self.im_conf if conf is None else conf) > self.min_conf_thr

    # -- clean-up ------------------------------------------------------------------------------
    @torch.no_grad()
    def clean_pointcloud(self, tol: float = 0.001, max_bad_conf: float = 0.0) -> torch.Tensor:
        """Per-image confidence [N,H,W] after visibility clean-up: a point of image i that projects
        inside image j in front of j's depth (depth < (1-tol) * depth_j) while less confident than
        j's pixel gets conf ``min(conf, max_bad_conf)``. Images are visited in order (i, then j),
        each step seeing the confidences lowered before it, as DUSt3R does."""
        if not 0 <= tol < 1:
            raise ValueError(f"tol must be in [0, 1), got {tol}")
        conf = self.im_conf.clone()
        c2w, K, depth, pts = self.cam2world(), self.intrinsics(), self.depthmaps(), self.pts3d()
        w2c = torch.linalg.inv(c2w)
        h, w = self.hw
        for i in range(self.n):
            for j in range(self.n):
                if i == j:
                    continue
                cam = pts[i] @ w2c[j, :3, :3].T + w2c[j, :3, 3]
                z = cam[..., 2]
                uv = cam[..., :2] / z[..., None] * K[j, [0, 1], [0, 1]] + K[j, :2, 2]
                u, v = uv.round().long().unbind(-1)
                vis = (z > 0) & (u >= 0) & (u < w) & (v >= 0) & (v < h)
                uu, vv = u[vis], v[vis]
                bad = (z[vis] < (1 - tol) * depth[j][vv, uu]) & (conf[i][vis] < conf[j][vv, uu])
                mask = vis.clone()
                mask[vis] = bad
                conf[i][mask] = conf[i][mask].clamp(max=max_bad_conf)
        return conf


def global_align(pred: dict, niter: int = 300, lr: float = 0.01, schedule: str = "linear",
                 cam2world=None, focals=None, principal_points=None, **kwargs) -> GlobalAligner:
    """Build a ``GlobalAligner``, apply presets (all images), ``init_mst`` and ``optimize``."""
    ga = GlobalAligner(pred, **kwargs)
    if cam2world is not None:
        ga.preset_poses(cam2world)
    if focals is not None:
        ga.preset_focals(focals)
    if principal_points is not None:
        ga.preset_principal_points(principal_points)
    ga.init_mst()
    if niter > 0:
        ga.optimize(niter=niter, lr=lr, schedule=schedule)
    return ga

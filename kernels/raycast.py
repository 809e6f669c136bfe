"""Triangle-mesh ray casting with Warp (BVH + ``wp.mesh_query_ray``): RGB-D rendering and visibility.

``RayCaster(vertices, faces, colors)`` builds the BVH once; then
- ``render(K, cam2world, width, height, max_depth)`` renders a pinhole RGB-D frame,
- ``cast(origins, directions, max_t)`` casts arbitrary rays,
- ``visible(points, eyes, normals)`` tells which points some eye sees (shadow rays).

Camera convention (OpenCV, as ScanNet poses): camera x right, y down, z forward; pixel ``(u, v)`` has
its centre at ``(u, v)`` in the intrinsics' coordinates (so ``cx = 319.5`` is the centre of a 640 wide
image); ``cam2world`` [4,4] maps camera coordinates to world coordinates. Depth is the z-depth along
the camera axis in the mesh's units (metres), 0 where nothing is hit.

Torch tensors in and out, on the caller's device; the kernels run on that device (CPU or CUDA).
"""
from __future__ import annotations

import numpy as np
import torch

from kernels.runtime import check_positive, check_tensor, launch, small_matrix, warp, warp_device

__all__ = ["RayCaster", "render"]

wp = warp()


@wp.func
def _hit_color(colors: wp.array2d(dtype=wp.float32), faces: wp.array2d(dtype=wp.int32),
               per_vertex: int, face: int, bu: float, bv: float, c: int):
    if per_vertex == 0:
        return colors[face, c]
    # Warp's barycentrics: p = u * p0 + v * p1 + (1 - u - v) * p2
    return (bu * colors[faces[face, 0], c] + bv * colors[faces[face, 1], c]
            + (1.0 - bu - bv) * colors[faces[face, 2], c])


@wp.kernel
def _render_kernel(mesh: wp.uint64, rot: wp.mat33, origin: wp.vec3,
                   fx: float, fy: float, cx: float, cy: float, max_depth: float,
                   colors: wp.array2d(dtype=wp.float32), faces: wp.array2d(dtype=wp.int32),
                   per_vertex: int,
                   depth: wp.array2d(dtype=wp.float32), color: wp.array3d(dtype=wp.uint8),
                   face_id: wp.array2d(dtype=wp.int32)):
    v, u = wp.tid()
    # camera ray with unit z: the hit parameter t is the z-depth itself
    d_cam = wp.vec3((float(u) - cx) / fx, (float(v) - cy) / fy, 1.0)
    q = wp.mesh_query_ray(mesh, origin, rot * d_cam, max_depth)
    if q.result:
        depth[v, u] = q.t
        face_id[v, u] = q.face
        for c in range(3):
            value = _hit_color(colors, faces, per_vertex, q.face, q.u, q.v, c)
            color[v, u, c] = wp.uint8(wp.clamp(wp.round(value), 0.0, 255.0))
    else:
        depth[v, u] = 0.0
        face_id[v, u] = -1
        for c in range(3):
            color[v, u, c] = wp.uint8(0)


@wp.kernel
def _cast_kernel(mesh: wp.uint64, origins: wp.array(dtype=wp.vec3), dirs: wp.array(dtype=wp.vec3),
                 max_t: float, t_out: wp.array(dtype=wp.float32), face_out: wp.array(dtype=wp.int32)):
    i = wp.tid()
    q = wp.mesh_query_ray(mesh, origins[i], dirs[i], max_t)
    if q.result:
        t_out[i] = q.t
        face_out[i] = q.face
    else:
        t_out[i] = -1.0
        face_out[i] = -1


@wp.kernel
def _visible_kernel(mesh: wp.uint64, points: wp.array(dtype=wp.vec3), normals: wp.array(dtype=wp.vec3),
                    use_normals: int, eyes: wp.array(dtype=wp.vec3), eps: float,
                    out: wp.array(dtype=wp.uint8)):
    i = wp.tid()
    p = points[i]
    n = wp.vec3(0.0, 0.0, 0.0)
    if use_normals != 0:
        n = normals[i]
    out[i] = wp.uint8(0)
    n_eyes = eyes.shape[0]
    for j in range(n_eyes):
        k = (i + j) % n_eyes  # each point starts at another eye: seen points stop early
        to_eye = eyes[k] - p
        dist = wp.length(to_eye)
        if dist > 2.0 * eps:
            if use_normals == 0 or wp.dot(n, to_eye) > 0.0:
                # leave the point's own surface: along its normal, or towards the eye without one
                start = p + to_eye * (eps / dist)
                if use_normals != 0:
                    start = p + n * eps
                ray = eyes[k] - start
                # t is in units of |ray|: the eye sits at t = 1
                q = wp.mesh_query_ray(mesh, start, ray, 1.0)
                if not q.result or q.t * wp.length(ray) > wp.length(ray) - eps:
                    out[i] = wp.uint8(1)
                    return


def _as_tensor(name, value, device, dtype):
    if isinstance(value, np.ndarray):
        value = torch.from_numpy(np.ascontiguousarray(value))
    if not isinstance(value, torch.Tensor):
        raise TypeError(f"{name} must be a torch.Tensor or numpy array, got {type(value).__name__}")
    return value.to(device=device if device is not None else value.device, dtype=dtype).contiguous()


class RayCaster:
    """A triangle mesh with a BVH, built once, for rendering and ray queries.

    Args:
        vertices: [V,3] float (metres). Torch tensor or numpy array.
        faces: [F,3] integer vertex indices.
        colors: optional colours, [F,3] per face or [V,3] per vertex (interpolated), uint8 or float
            in 0..255. When F == V the colours are taken per face.
        device: where the BVH lives and the kernels run; default: ``vertices``' device (CPU for numpy).
    """

    def __init__(self, vertices, faces, colors=None, device=None):
        device = torch.device(device) if device is not None else (
            vertices.device if isinstance(vertices, torch.Tensor) else torch.device("cpu"))
        warp_device(device)  # validates the device type
        self.device = device
        self.vertices = _as_tensor("vertices", vertices, device, torch.float32)
        self.faces = _as_tensor("faces", faces, device, torch.int32)
        check_tensor("vertices", self.vertices, ndim=2, last_dim=3, finite=True)
        check_tensor("faces", self.faces, ndim=2, last_dim=3)
        if self.faces.shape[0] == 0:
            raise ValueError("faces is empty: a mesh needs at least one triangle")
        n_v, n_f = self.vertices.shape[0], self.faces.shape[0]
        if int(self.faces.min()) < 0 or int(self.faces.max()) >= n_v:
            raise ValueError(f"faces holds vertex indices outside [0, {n_v})")
        if colors is None:
            colors = torch.full((n_f, 3), 255.0)
        self.colors = _as_tensor("colors", colors, device, torch.float32)
        check_tensor("colors", self.colors, ndim=2, last_dim=3)
        if self.colors.shape[0] == n_f:
            self.per_vertex = 0
        elif self.colors.shape[0] == n_v:
            self.per_vertex = 1
        else:
            raise ValueError(f"colors must have {n_f} (per face) or {n_v} (per vertex) rows, "
                             f"got {self.colors.shape[0]}")
        self._points_wp = wp.from_torch(self.vertices, dtype=wp.vec3)
        self._indices_wp = wp.from_torch(self.faces.reshape(-1))
        self.mesh = wp.Mesh(points=self._points_wp, indices=self._indices_wp)

    def render(self, K, cam2world, width: int, height: int, max_depth: float = 20.0) -> dict:
        """Render one pinhole frame.

        Args:
            K: [3,3] intrinsics (fx, fy, cx, cy in pixels); cam2world: [4,4] camera-to-world pose.
            width, height: image size in pixels; max_depth: farthest z-depth that counts as a hit (m).
        Returns:
            dict ``depth`` [H,W] float32 z-depth (0 = no hit), ``color`` [H,W,3] uint8,
            ``face_id`` [H,W] int32 (-1 = no hit), on the caster's device.
        """
        K = small_matrix("K", K, (3, 3))
        pose = small_matrix("cam2world", cam2world, (4, 4))
        width, height = int(width), int(height)
        if width <= 0 or height <= 0:
            raise ValueError(f"width and height must be positive, got {width}x{height}")
        max_depth = check_positive("max_depth", max_depth)
        depth = torch.empty((height, width), dtype=torch.float32, device=self.device)
        color = torch.empty((height, width, 3), dtype=torch.uint8, device=self.device)
        face_id = torch.empty((height, width), dtype=torch.int32, device=self.device)
        rot = wp.mat33(*pose[:3, :3].reshape(-1).tolist())
        origin = wp.vec3(*pose[:3, 3].tolist())
        launch(_render_kernel, (height, width),
               [self.mesh.id, rot, origin, float(K[0, 0]), float(K[1, 1]), float(K[0, 2]),
                float(K[1, 2]), max_depth, self.colors, self.faces, self.per_vertex,
                depth, color, face_id], self.device)
        return {"depth": depth, "color": color, "face_id": face_id}

    def cast(self, origins: torch.Tensor, directions: torch.Tensor, max_t: float = 1e6) -> dict:
        """Closest hit of each ray ``origin + t * direction`` with 0 <= t < max_t.

        Args: origins, directions: [R,3] float32 on the caster's device (directions need not be unit).
        Returns: dict ``t`` [R] float32 in units of each direction's length (-1 = no hit),
            ``face`` [R] int32 (-1 = no hit).
        """
        check_tensor("origins", origins, ndim=2, last_dim=3, dtypes=(torch.float32,))
        check_tensor("directions", directions, ndim=2, last_dim=3, dtypes=(torch.float32,))
        self._check_device(origins=origins, directions=directions)
        if origins.shape != directions.shape:
            raise ValueError(f"origins {tuple(origins.shape)} and directions {tuple(directions.shape)} differ")
        max_t = check_positive("max_t", max_t)
        n = origins.shape[0]
        t = torch.empty(n, dtype=torch.float32, device=self.device)
        face = torch.empty(n, dtype=torch.int32, device=self.device)
        if n:
            launch(_cast_kernel, n, [self.mesh.id, wp.from_torch(origins.contiguous(), dtype=wp.vec3),
                                     wp.from_torch(directions.contiguous(), dtype=wp.vec3),
                                     max_t, t, face], self.device)
        return {"t": t, "face": face}

    def visible(self, points: torch.Tensor, eyes: torch.Tensor, normals: torch.Tensor | None = None,
                eps: float = 1e-3) -> torch.Tensor:
        """Which points at least one eye sees along an unobstructed straight line.

        Args:
            points: [N,3] float32 (surface points); eyes: [K,3] float32 viewpoints.
            normals: optional [N,3] float32 unit surface normals; a point only counts as seen by an
                eye in front of its surface, and its shadow ray starts ``eps`` off the surface along
                the normal (without normals: ``eps`` towards the eye).
            eps: offset (m) that keeps a shadow ray from hitting its own surface; an eye within
                ``2 eps`` of the point does not count.
        Returns: bool [N] on the caster's device.
        """
        check_tensor("points", points, ndim=2, last_dim=3, dtypes=(torch.float32,))
        check_tensor("eyes", eyes, ndim=2, last_dim=3, dtypes=(torch.float32,))
        if normals is not None:
            check_tensor("normals", normals, ndim=2, last_dim=3, dtypes=(torch.float32,))
            if normals.shape != points.shape:
                raise ValueError(f"normals {tuple(normals.shape)} must match points {tuple(points.shape)}")
        self._check_device(points=points, eyes=eyes, normals=normals)
        eps = check_positive("eps", eps)
        out = torch.zeros(points.shape[0], dtype=torch.uint8, device=self.device)
        if points.shape[0] and eyes.shape[0]:
            use_normals = normals is not None
            normals_wp = wp.from_torch((normals if use_normals else points).contiguous(), dtype=wp.vec3)
            launch(_visible_kernel, points.shape[0],
                   [self.mesh.id, wp.from_torch(points.contiguous(), dtype=wp.vec3), normals_wp,
                    int(use_normals), wp.from_torch(eyes.contiguous(), dtype=wp.vec3), eps, out],
                   self.device)
        return out.bool()

    def _check_device(self, **tensors):
        for name, value in tensors.items():
            if value is not None and value.device != self.device:
                raise ValueError(f"{name} is on {value.device} but the RayCaster is on {self.device}")


def render(vertices, faces, colors, K, cam2world, width: int, height: int,
           max_depth: float = 20.0, device=None) -> dict:
    """One-shot ``RayCaster(vertices, faces, colors, device).render(K, cam2world, width, height, max_depth)``."""
    return RayCaster(vertices, faces, colors, device).render(K, cam2world, width, height, max_depth)

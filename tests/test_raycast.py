"""kernels.raycast against trimesh's own ray-triangle code (no embree) and pinhole geometry."""
import numpy as np
import pytest
import torch
from trimesh.ray.ray_triangle import ray_triangle_id

from kernels.raycast import RayCaster, render
from tun3d.data.synthetic.mesh import MeshBuilder
from tun3d.data.synthetic.trajectory import look_pose

K_SMALL = np.array([[40.0, 0.0, 23.5], [0.0, 40.0, 17.5], [0.0, 0.0, 1.0]])  # 48 x 36 pixels
W, H = 48, 36


class _AllTriangles:
    """Stand-in for trimesh's rtree index (rtree is not installed): every triangle whose bounds
    overlap the query box is a candidate, so trimesh's own intersection math decides."""

    def __init__(self, triangles):
        self.lo, self.hi = triangles.min(axis=1), triangles.max(axis=1)
        self.bounds = np.r_[self.lo.min(0), self.hi.max(0)]

    def intersection(self, box):
        box = np.asarray(box)
        hit = np.all(self.lo <= box[3:], axis=1) & np.all(self.hi >= box[:3], axis=1)
        return np.flatnonzero(hit)


def _room_mesh(seed=0):
    """A 4 x 3 x 2.6 m room (inward faces) with two boxes, coarse tiles: a few hundred triangles."""
    b = MeshBuilder(np.random.default_rng(seed))
    h = 2.6
    corners = [(-2, -1.5), (-2, 1.5), (2, 1.5), (2, -1.5), (-2, -1.5)]  # clockwise: room on the right
    for (ax, ay), (bx, by) in zip(corners[:-1], corners[1:]):
        b.add_rect((ax, ay, 0), (bx - ax, by - ay, 0), (0, 0, h), (200, 180, 160), 0.7, 0)
    b.add_rect((-2, -1.5, 0), (4, 0, 0), (0, 3, 0), (120, 90, 60), 0.8, 1)
    b.add_rect((-2, -1.5, h), (0, 3, 0), (4, 0, 0), (230, 230, 230), 0.8, 2)
    b.add_box((0.3, 0.2, 0), (1.1, 0.9, 0.75), (60, 80, 130), 0.3, 0, bottom=False)
    b.add_box((-1.2, -1.0, 0.4), (-0.7, -0.4, 1.9), (140, 50, 50), 0.3, 1)
    mesh, *_ = b.build()
    return mesh


def _trimesh_first_hits(mesh, origins, dirs):
    tris = mesh.triangles.astype(np.float64)
    index_tri, index_ray, loc = ray_triangle_id(tris, origins, dirs, tree=_AllTriangles(tris),
                                                multiple_hits=False)
    face = np.full(len(origins), -1)
    point = np.full((len(origins), 3), np.nan)
    face[index_ray], point[index_ray] = index_tri, loc
    return face, point


def _pixel_rays(K, pose, w, h):
    v, u = np.mgrid[0:h, 0:w]
    d_cam = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u, float)], -1)
    dirs = d_cam.reshape(-1, 3) @ pose[:3, :3].T
    return np.repeat(pose[None, :3, 3], len(dirs), 0), dirs


def _caster(mesh, device, colors=None):
    colors = np.asarray(mesh.visual.face_colors[:, :3]) if colors is None else colors
    return RayCaster(torch.tensor(mesh.vertices, dtype=torch.float32, device=device),
                     torch.tensor(mesh.faces, device=device), torch.as_tensor(colors, device=device))


POSES = [look_pose((0.2, -0.3, 1.5), 0.4, -0.3), look_pose((-1.5, 1.0, 1.2), -0.8, -0.5),
         look_pose((1.6, -1.2, 2.2), 2.5, -0.7)]


@pytest.mark.parametrize("pose", POSES)
def test_depth_matches_trimesh(device, pose):
    mesh = _room_mesh()
    out = _caster(mesh, device).render(K_SMALL, pose, W, H, max_depth=20.0)
    assert out["depth"].device.type == device.type and out["depth"].shape == (H, W)
    depth, face = out["depth"].cpu().numpy(), out["face_id"].cpu().numpy()
    origins, dirs = _pixel_rays(K_SMALL, pose, W, H)
    ref_face, ref_point = _trimesh_first_hits(mesh, origins, dirs)
    ref_depth = (ref_point - origins) @ pose[:3, 2]  # z-depth along the camera axis
    both = (ref_face >= 0) & (face.reshape(-1) >= 0)
    assert both.mean() > 0.99  # a closed room: (nearly) every ray hits
    np.testing.assert_array_less(np.abs(depth.reshape(-1)[both] - ref_depth[both]), 1e-3)
    # same triangle except where a ray grazes an edge between two triangles at the same depth
    assert (face.reshape(-1)[both] == ref_face[both]).mean() > 0.97
    colors = np.asarray(mesh.visual.face_colors[:, :3])
    hit = face >= 0
    np.testing.assert_array_equal(out["color"].cpu().numpy()[hit], colors[face[hit]])
    assert np.all(out["color"].cpu().numpy()[~hit] == 0) and np.all(depth[~hit] == 0)


def test_backprojection_lands_on_the_surface(device):
    mesh = _room_mesh(1)
    pose = POSES[0]
    out = _caster(mesh, device).render(K_SMALL, pose, W, H)
    depth, face = out["depth"].cpu().numpy(), out["face_id"].cpu().numpy()
    v, u = np.nonzero(depth > 0)
    z = depth[v, u]
    cam = np.stack([(u - K_SMALL[0, 2]) / K_SMALL[0, 0] * z, (v - K_SMALL[1, 2]) / K_SMALL[1, 1] * z, z], 1)
    world = cam @ pose[:3, :3].T + pose[:3, 3]
    tri = mesh.triangles[face[v, u]]
    normal = mesh.face_normals[face[v, u]]
    # on the plane of the triangle that was hit, and inside it
    np.testing.assert_array_less(np.abs(np.einsum("ij,ij->i", world - tri[:, 0], normal)), 1e-4)
    e0, e1, p = tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0], world - tri[:, 0]
    gram = np.stack([np.stack([np.einsum("ij,ij->i", e0, e0), np.einsum("ij,ij->i", e0, e1)], -1),
                     np.stack([np.einsum("ij,ij->i", e1, e0), np.einsum("ij,ij->i", e1, e1)], -1)], -2)
    rhs = np.stack([np.einsum("ij,ij->i", p, e0), np.einsum("ij,ij->i", p, e1)], -1)
    bary = np.linalg.solve(gram, rhs[..., None])[..., 0]
    assert np.all(bary > -1e-4) and np.all(bary.sum(1) < 1 + 1e-4)
    # and projecting it again gives back its pixel
    back = (world - pose[:3, 3]) @ pose[:3, :3]
    uv = back[:, :2] / back[:, 2:] * np.diag(K_SMALL)[:2] + K_SMALL[:2, 2]
    np.testing.assert_allclose(uv, np.stack([u, v], 1), atol=1e-3)


def test_vertex_colors_are_interpolated(device):
    # one triangle facing the camera; vertex colours red/green/blue
    vertices = np.array([[-1, -1, 2.0], [1, -1, 2.0], [0, 1, 2.0]], np.float32)
    colors = np.array([[255, 0, 0], [0, 255, 0], [0, 0, 255]], np.uint8)
    rc = RayCaster(torch.tensor(vertices, device=device), torch.tensor([[0, 1, 2]], device=device),
                   torch.tensor(colors, device=device))
    # V == F would be ambiguous only with one vertex per face; here V=3, F=1: per vertex
    assert rc.per_vertex == 1
    out = rc.render(K_SMALL, np.eye(4), W, H)
    depth, color = out["depth"].cpu().numpy(), out["color"].cpu().numpy().astype(float)
    v, u = np.nonzero(depth > 0)
    assert len(v) > 50
    np.testing.assert_allclose(depth[v, u], 2.0, atol=1e-6)
    x = (u - K_SMALL[0, 2]) / K_SMALL[0, 0] * 2.0
    y = (v - K_SMALL[1, 2]) / K_SMALL[1, 1] * 2.0
    # barycentric weights of (x, y) in the triangle, solved by hand
    T = np.array([[vertices[0, 0] - vertices[2, 0], vertices[1, 0] - vertices[2, 0]],
                  [vertices[0, 1] - vertices[2, 1], vertices[1, 1] - vertices[2, 1]]])
    l01 = np.linalg.solve(T, np.stack([x - vertices[2, 0], y - vertices[2, 1]]))
    weights = np.stack([l01[0], l01[1], 1 - l01[0] - l01[1]], 1)
    np.testing.assert_allclose(color[v, u], weights @ colors.astype(float), atol=1.0)


def test_cast_matches_trimesh(device):
    mesh = _room_mesh(2)
    rng = np.random.default_rng(0)
    origins = rng.uniform((-1.9, -1.4, 0.05), (1.9, 1.4, 2.5), size=(300, 3))
    dirs = rng.standard_normal((300, 3)) * rng.uniform(0.3, 3.0, (300, 1))  # not unit length
    rc = _caster(mesh, device)
    out = rc.cast(torch.tensor(origins, dtype=torch.float32, device=device),
                  torch.tensor(dirs, dtype=torch.float32, device=device))
    t, face = out["t"].cpu().numpy(), out["face"].cpu().numpy()
    ref_face, ref_point = _trimesh_first_hits(mesh, origins, dirs)
    # origins inside the boxes see their inner faces: both agree there too
    ok = (ref_face >= 0) & (face >= 0)
    assert ok.mean() > 0.99 and np.all((t < 0) == (face < 0))
    ref_t = np.linalg.norm(ref_point - origins, axis=1) / np.linalg.norm(dirs, axis=1)
    np.testing.assert_allclose(t[ok], ref_t[ok], atol=1e-4)
    # max_t in units of the direction's length
    short = rc.cast(torch.tensor(origins, dtype=torch.float32, device=device),
                    torch.tensor(dirs, dtype=torch.float32, device=device), max_t=0.5)
    st = short["t"].cpu().numpy()
    check = ok & (np.abs(ref_t - 0.5) > 1e-4)
    assert check.sum() > 250 and (ref_t[check] < 0.5).any() and (ref_t[check] > 0.5).any()
    np.testing.assert_array_equal((st >= 0)[check], ref_t[check] < 0.5)


def test_visible(device):
    mesh = _room_mesh(3)
    rc = _caster(mesh, device)
    eye = torch.tensor([[-1.8, 1.3, 1.5]], device=device)
    # floor under the table (hidden), floor in the open (seen), the top of the table (seen),
    # the far side of the table (its face looks away from the eye), and a floor point seen from below
    points = torch.tensor([[0.7, 0.5, 0.0], [-1.5, 1.0, 0.0], [0.7, 0.5, 0.75], [1.1, 0.5, 0.4],
                           [-1.5, 1.0, 0.0]], device=device)
    normals = torch.tensor([[0, 0, 1.0], [0, 0, 1], [0, 0, 1], [1, 0, 0], [0, 0, -1]], device=device)
    seen = rc.visible(points, eye, normals).cpu().tolist()
    assert seen == [False, True, True, False, False]
    # without normals the face orientation does not matter, occlusion does (the side face's own
    # box hides it: its shadow ray starts inside the box)
    assert rc.visible(points, eye).cpu().tolist() == [False, True, True, False, True]
    two_eyes = torch.cat([eye, torch.tensor([[1.9, 0.5, 0.1]], device=device)])
    assert rc.visible(points[3:4], two_eyes, normals[3:4]).cpu().tolist() == [True]
    assert rc.visible(points[:0], eye).shape == (0,)


def test_module_render_and_numpy_inputs():
    mesh = _room_mesh()
    colors = np.asarray(mesh.visual.face_colors[:, :3])
    a = render(np.asarray(mesh.vertices, np.float32), np.asarray(mesh.faces), colors, K_SMALL, POSES[1], W, H)
    b = _caster(mesh, "cpu").render(torch.tensor(K_SMALL), torch.tensor(POSES[1]), W, H)
    for key in ("depth", "color", "face_id"):
        assert torch.equal(a[key], b[key])
    # max_depth cuts hits farther away
    near = _caster(mesh, "cpu").render(K_SMALL, POSES[1], W, H, max_depth=1.5)
    far_hit = b["depth"] >= 1.5
    assert far_hit.any() and torch.all(near["depth"][far_hit] == 0)
    assert torch.equal(near["depth"][~far_hit], b["depth"][~far_hit])


def test_bad_inputs():
    mesh = _room_mesh()
    v = torch.tensor(mesh.vertices, dtype=torch.float32)
    f = torch.tensor(mesh.faces)
    with pytest.raises(ValueError, match="faces"):
        RayCaster(v, f[:0])
    with pytest.raises(ValueError, match="outside"):
        RayCaster(v, f + len(v))
    with pytest.raises(ValueError, match="colors"):
        RayCaster(v, f, torch.zeros(5, 3))
    with pytest.raises(ValueError, match="vertices"):
        RayCaster(v[:, :2], f)
    with pytest.raises(TypeError, match="vertices"):
        RayCaster([[0, 0, 0]], f)
    rc = RayCaster(v, f)
    with pytest.raises(ValueError, match="K"):
        rc.render(np.eye(4), np.eye(4), W, H)
    with pytest.raises(ValueError, match="cam2world"):
        rc.render(K_SMALL, np.full((4, 4), np.nan), W, H)
    with pytest.raises(ValueError, match="width"):
        rc.render(K_SMALL, np.eye(4), 0, H)
    with pytest.raises(ValueError, match="max_depth"):
        rc.render(K_SMALL, np.eye(4), W, H, max_depth=-1)
    with pytest.raises(ValueError, match="directions"):
        rc.cast(torch.zeros(3, 3), torch.zeros(2, 3))
    with pytest.raises(TypeError, match="points"):
        rc.visible(torch.zeros(3, 3, dtype=torch.float64), torch.zeros(1, 3))

import numpy as np
import pytest
import torch

from tun3d.model.walls import WALL_PARAMETERIZATIONS, get_wall_param


def _room_walls(x0, y0, x1, y1, h):
    """The 4 walls of an axis-aligned room, in the convention (centroid on the right of a->b)."""
    corners = [(x0, y0), (x0, y1), (x1, y1), (x1, y0)]  # clockwise seen from above
    walls = []
    for (ax, ay), (bx, by) in zip(corners, corners[1:] + corners[:1]):
        walls.append([[ax, ay, 0], [bx, by, 0], [ax, ay, h], [bx, by, h]])
    return torch.tensor(walls, dtype=torch.float64)


def _random_vertical_walls(n, g, floor_at_zero):
    ang = torch.rand(n, generator=g, dtype=torch.float64) * 2 * np.pi
    length = 0.5 + 4 * torch.rand(n, generator=g, dtype=torch.float64)
    a = torch.rand(n, 2, generator=g, dtype=torch.float64) * 6 - 3
    b = a + length[:, None] * torch.stack([ang.cos(), ang.sin()], 1)
    z0 = torch.zeros(n, dtype=torch.float64) if floor_at_zero else torch.rand(n, generator=g, dtype=torch.float64) * 0.3
    h = 2 + torch.rand(n, generator=g, dtype=torch.float64)
    bottom_a = torch.cat([a, z0[:, None]], 1)
    bottom_b = torch.cat([b, z0[:, None]], 1)
    up = torch.zeros(n, 3, dtype=torch.float64)
    up[:, 2] = h
    return torch.stack([bottom_a, bottom_b, bottom_a + up, bottom_b + up], 1)


@pytest.mark.parametrize("name", sorted(WALL_PARAMETERIZATIONS))
def test_parameterization_round_trip(name):
    param = get_wall_param(name)
    g = torch.Generator().manual_seed(1)
    quads = _random_vertical_walls(40, g, floor_at_zero=(name == "bev"))
    loc = torch.rand(40, param.location_dim, generator=g, dtype=torch.float64) * 4 - 2
    params = param.encode(quads, loc)
    assert params.shape == (40, param.n_params)
    torch.testing.assert_close(param.decode(params, loc), quads)


@pytest.mark.parametrize("name", sorted(WALL_PARAMETERIZATIONS))
def test_activate_is_inverse_of_raw_encoding(name):
    """decode_raw(raw) must equal decode(activate(raw)), and activate maps onto valid params."""
    param = get_wall_param(name)
    g = torch.Generator().manual_seed(2)
    raw = torch.randn(10, param.n_params, generator=g, dtype=torch.float64)
    loc = torch.randn(10, param.location_dim, generator=g, dtype=torch.float64)
    act = param.activate(raw)
    torch.testing.assert_close(param.decode_raw(raw, loc), param.decode(act, loc))
    # activated params of a decoded wall encode back to themselves (a fixed point)
    torch.testing.assert_close(param.encode(param.decode(act, loc), loc), act)


def test_bev_hand_values():
    param = get_wall_param("bev")
    quad = torch.tensor([[[1.0, 2.0, 0.0], [4.0, 2.0, 0.0], [1.0, 2.0, 2.5], [4.0, 2.0, 2.5]]])
    p = torch.tensor([[0.32, 1.92]])
    torch.testing.assert_close(param.encode(quad, p), torch.tensor([[0.68, 0.08, 3.68, 0.08, 2.5]]))
    raw = torch.tensor([[0.68, 0.08, 3.68, 0.08, float(np.log(2.5))]])
    torch.testing.assert_close(param.decode_raw(raw, p), quad)


def test_pq_normal_points_into_room():
    param = get_wall_param("pq")
    walls = _room_walls(0, 0, 3, 3, 2.5)
    loc = torch.zeros(4, 3, dtype=torch.float64)
    params = param.encode(walls, loc)
    normals, centres = params[:, 5:8], params[:, :3]
    inward = torch.tensor([1.5, 1.5, 1.25], dtype=torch.float64) - centres
    assert bool(((normals * inward).sum(1) > 0).all())
    torch.testing.assert_close(params[:, 3], torch.full((4,), 3.0, dtype=torch.float64))
    torch.testing.assert_close(params[:, 4], torch.full((4,), 2.5, dtype=torch.float64))


def test_unknown_parameterization():
    with pytest.raises(ValueError, match="unknown wall parameterization"):
        get_wall_param("nope")

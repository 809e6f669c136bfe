"""The four wall parameterizations of the paper.

A wall is a quad ``(4, 3)`` ``[a_bottom, b_bottom, a_top, b_top]`` (metres, z up, floor z=0);
walking a -> b, the scene's centroid is on the right (the orientation rule lives in
``tun3d.data.transforms.orient_walls``; ``tun3d.model.collate`` applies it to every batch).

A parameterization maps a wall and a location ``p`` (the BEV cell ``(x, y)`` or the 3D voxel
``(x, y, z)`` that predicts it) to a parameter vector and back:

- ``encode(quads [P,4,3], p [P,D]) -> params [P,n]``: regression targets;
- ``activate(raw [P,n]) -> params [P,n]``: network output -> parameters (exp for positive ones,
  normalisation for unit vectors); the L1 loss compares ``activate(raw)`` with ``encode(gt)``;
- ``decode(params [P,n], p [P,D]) -> quads [P,4,3]``.

===============  ====  ===  ==================================================================
name             n     D    parameters
===============  ====  ===  ==================================================================
``bev``          5     2    ``(ax-px, ay-py, bx-px, by-py, h)``, h the absolute top z (paper,
                            default; raw[4] is log h). Bottom at z=0, top at z=h.
``2x3d_height``  7     3    3D offsets of a_bottom and b_bottom, height dh (raw[6] is log dh)
``4x3d``         12    3    3D offsets of the four corners
``pq``           8     3    centre offset (3), length, height (log in raw), unit normal (3)
                            pointing to the right of a -> b (towards the room)
===============  ====  ===  ==================================================================
"""
from __future__ import annotations

import torch
import torch.nn.functional as F

__all__ = ["WallParameterization", "WALL_PARAMETERIZATIONS", "get_wall_param",
           "wall_centres"]


def wall_centres(quads: torch.Tensor, dim: int) -> torch.Tensor:
    """Mean of each quad's corners, first ``dim`` coordinates: [W,dim] (the assignment centre)."""
    return quads.mean(dim=1)[:, :dim]


def _pair_mean(quads, i, j):
    return 0.5 * (quads[:, i] + quads[:, j])


class WallParameterization:
    """Base class; see the module docstring. ``n_params``: length of a parameter vector;
    ``location_dim``: 2 (predicted on the BEV grid) or 3 (on 3D voxels)."""
    name: str
    n_params: int
    location_dim: int

    def encode(self, quads: torch.Tensor, locations: torch.Tensor) -> torch.Tensor:
        raise NotImplementedError

    def activate(self, raw: torch.Tensor) -> torch.Tensor:
        raise NotImplementedError

    def decode(self, params: torch.Tensor, locations: torch.Tensor) -> torch.Tensor:
        raise NotImplementedError

    def decode_raw(self, raw: torch.Tensor, locations: torch.Tensor) -> torch.Tensor:
        """Network output [P,n] -> quads [P,4,3]."""
        return self.decode(self.activate(raw), locations)

    def __repr__(self):
        return f"{type(self).__name__}(name={self.name!r})"


class BevWalls(WallParameterization):
    """2x2D offsets + height (the paper's default): floor corners' x-y offsets from a BEV cell and
    the absolute top height. Encoding averages each corner's bottom and top x-y and the two top z."""
    name, n_params, location_dim = "bev", 5, 2

    def encode(self, quads, locations):
        a = _pair_mean(quads, 0, 2)[:, :2] - locations
        b = _pair_mean(quads, 1, 3)[:, :2] - locations
        h = 0.5 * (quads[:, 2, 2] + quads[:, 3, 2])
        return torch.cat([a, b, h[:, None]], dim=1)

    def activate(self, raw):
        return torch.cat([raw[:, :4], raw[:, 4:5].exp()], dim=1)

    def decode(self, params, locations):
        a = params[:, 0:2] + locations
        b = params[:, 2:4] + locations
        zero = params.new_zeros(params.shape[0], 1)
        h = params[:, 4:5]
        return torch.stack([torch.cat([a, zero], 1), torch.cat([b, zero], 1),
                            torch.cat([a, h], 1), torch.cat([b, h], 1)], dim=1)


class Offsets3DHeight(WallParameterization):
    """2x3D offsets + height: 3D offsets of the two bottom corners and one vertical height dh
    (the mean of the two corners' vertical extents)."""
    name, n_params, location_dim = "2x3d_height", 7, 3

    def encode(self, quads, locations):
        dh = 0.5 * ((quads[:, 2, 2] - quads[:, 0, 2]) + (quads[:, 3, 2] - quads[:, 1, 2]))
        return torch.cat([quads[:, 0] - locations, quads[:, 1] - locations, dh[:, None]], dim=1)

    def activate(self, raw):
        return torch.cat([raw[:, :6], raw[:, 6:7].exp()], dim=1)

    def decode(self, params, locations):
        a = params[:, 0:3] + locations
        b = params[:, 3:6] + locations
        up = F.pad(params[:, 6:7], (2, 0))
        return torch.stack([a, b, a + up, b + up], dim=1)


class Offsets3D(WallParameterization):
    """4x3D offsets: the four corners as 3D offsets from the location (12 numbers)."""
    name, n_params, location_dim = "4x3d", 12, 3

    def encode(self, quads, locations):
        return (quads - locations[:, None]).reshape(-1, 12)

    def activate(self, raw):
        return raw

    def decode(self, params, locations):
        return params.reshape(-1, 4, 3) + locations[:, None]


class PQWalls(WallParameterization):
    """PQ-Transformer's rectangle: centre offset (3), length, height, unit normal (3).

    The normal points to the right of a -> b (towards the room); the wall direction is
    ``normalize(e_z x n)`` and the in-plane up direction ``n x direction``.
    """
    name, n_params, location_dim = "pq", 8, 3

    def encode(self, quads, locations):
        centre = quads.mean(dim=1) - locations
        along = (quads[:, 1] - quads[:, 0]) + (quads[:, 3] - quads[:, 2])
        up = (quads[:, 2] - quads[:, 0]) + (quads[:, 3] - quads[:, 1])
        length = 0.5 * ((quads[:, 1] - quads[:, 0]).norm(dim=-1) + (quads[:, 3] - quads[:, 2]).norm(dim=-1))
        height = 0.5 * ((quads[:, 2] - quads[:, 0]).norm(dim=-1) + (quads[:, 3] - quads[:, 1]).norm(dim=-1))
        normal = F.normalize(torch.cross(along, up, dim=-1), dim=-1)
        return torch.cat([centre, length[:, None], height[:, None], normal], dim=1)

    def activate(self, raw):
        return torch.cat([raw[:, :3], raw[:, 3:5].exp(), F.normalize(raw[:, 5:8], dim=-1)], dim=1)

    def decode(self, params, locations):
        centre = params[:, 0:3] + locations
        half_len, half_h = 0.5 * params[:, 3:4], 0.5 * params[:, 4:5]
        normal = params[:, 5:8]
        e_z = torch.zeros_like(normal)
        e_z[:, 2] = 1
        direction = F.normalize(torch.cross(e_z, normal, dim=-1), dim=-1)
        up = torch.cross(normal, direction, dim=-1)
        a_bottom = centre - half_len * direction - half_h * up
        b_bottom = centre + half_len * direction - half_h * up
        return torch.stack([a_bottom, b_bottom, a_bottom + 2 * half_h * up,
                            b_bottom + 2 * half_h * up], dim=1)


WALL_PARAMETERIZATIONS = {p.name: p for p in (BevWalls(), Offsets3DHeight(), Offsets3D(), PQWalls())}


def get_wall_param(name: str) -> WallParameterization:
    try:
        return WALL_PARAMETERIZATIONS[name]
    except KeyError:
        raise ValueError(f"unknown wall parameterization {name!r}; choose one of "
                         f"{sorted(WALL_PARAMETERIZATIONS)}") from None

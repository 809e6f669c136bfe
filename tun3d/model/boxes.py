"""Axis-aligned box helpers shared by the losses and the decoding."""
from __future__ import annotations

import torch

__all__ = ["decode_boxes", "box_to_corners"]


def decode_boxes(locations: torch.Tensor, reg: torch.Tensor) -> torch.Tensor:
    """Detection regression -> boxes: centre = p + reg[:3] (metres), size = exp(reg[3:6]).

    Args: locations float [L,3] (metres), reg float [L,6]. Returns float [L,6] (cx,cy,cz,dx,dy,dz).
    """
    return torch.cat([locations + reg[:, :3], reg[:, 3:6].exp()], dim=1)


def box_to_corners(boxes: torch.Tensor) -> torch.Tensor:
    """(cx,cy,cz,dx,dy,dz) [...,6] -> (x1,y1,z1,x2,y2,z2) [...,6]."""
    half = 0.5 * boxes[..., 3:6]
    return torch.cat([boxes[..., :3] - half, boxes[..., :3] + half], dim=-1)

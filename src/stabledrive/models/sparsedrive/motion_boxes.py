"""SparseDrive's 3D box layout as the motion-planning head reads it, and its frame transform.

An *anchor* is the network's box encoding, 11 values in the current lidar frame (x right,
y forward, z up): ``x, y, z [m], log w, log l, log h, sin yaw, cos yaw, vx, vy, vz [m/s]``; the
``w`` slot is the extent along the box's own x axis (the heading), ``l`` across it. A *decoded*
box replaces the logs by sizes and (sin, cos) by the yaw [rad]: ``x, y, z, w, l, h, yaw, vx,
vy, vz`` (10 values).
"""

from __future__ import annotations

import torch
from torch import Tensor

from stabledrive.models.sparsedrive.detection_blocks import COS_YAW, SIN_YAW, VX, X, Y, Z

__all__ = ["COS_YAW", "SIN_YAW", "SIZE", "VX", "VY", "X", "Y", "YAW", "Z",
           "current_from_previous", "project_anchors"]

SIZE = slice(3, 6)  # log w, log l, log h (anchors); w, l, h (decoded)
VY = VX + 1
YAW = 6  # in a decoded box


def current_from_previous(global_from_current: Tensor, global_from_previous: Tensor,
                          dtype: torch.dtype = torch.float32) -> Tensor:
    """The rigid transform (B, 4, 4) taking previous-frame lidar coordinates to current ones.

    Both inputs are (B, 4, 4) lidar -> global poses (upstream ``T_global``); the product is taken
    in float64, like upstream's numpy, then cast to ``dtype``.
    """
    current = global_from_current.to(torch.float64)
    previous = global_from_previous.to(torch.float64)
    return (torch.linalg.inv(current) @ previous).to(dtype)


def project_anchors(anchors: Tensor, transform: Tensor) -> Tensor:
    """Anchors (B, ..., 11) of a previous frame expressed in the current frame.

    ``transform`` (B, 4, 4) is ``current_from_previous``. Centres get the full rigid transform,
    the heading vector (cos, sin) and the velocity the rotation; sizes are kept. No motion is
    extrapolated over the time gap (upstream passes no time interval for the queue).
    """
    batch = anchors.shape[0]
    flat = anchors.reshape(batch, -1, anchors.shape[-1])  # (B, M, 11)
    transform = transform.to(anchors.dtype)
    rotation = transform[:, None, :3, :3]  # (B, 1, 3, 3)
    centre = (rotation @ flat[..., X:Z + 1, None]).squeeze(-1) + transform[:, None, :3, 3]
    heading = (rotation[..., :2, :2] @ flat[..., [COS_YAW, SIN_YAW], None]).squeeze(-1)
    velocity = (rotation @ flat[..., VX:, None]).squeeze(-1)
    projected = torch.cat([centre, flat[..., SIZE], heading[..., [1, 0]], velocity], dim=-1)
    return projected.reshape(anchors.shape)


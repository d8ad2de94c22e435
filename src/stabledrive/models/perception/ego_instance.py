"""The ego instance (SparseDrive): a feature of the ego vehicle from the front camera.

SparseDrive builds its ego query from the front camera's coarsest feature map (stride 32, 8 x 22
cells for a 704 x 256 input): conv 3 x 3 (stride 1) + norm, conv 3 x 3 (stride 2) + norm + ReLU,
global average pooling. The image is the only input: no ground-truth ego status (speed, CAN bus)
enters, here or anywhere in the network. The ego's past poses, the other input of the planner's
ego token, are added by the camera scene encoder (``camera_encoder``), which reads them from
``SceneBatch`` like the oracle encoder does.

Decisions where upstream differs: GroupNorm instead of BatchNorm (camera batches are a few
correlated frames per device, the reason the backbone's batch norm is frozen too); a sample
without its front camera gets the zero feature (``camera_mask``), not an error, so a partly
equipped sample still plans.
"""

from __future__ import annotations

from collections.abc import Sequence

from torch import Tensor, nn

from stabledrive.nuscenes_names import CAMERA_CHANNELS

__all__ = ["FRONT_CAMERA", "EgoInstance"]

#: Index of CAM_FRONT in the camera order of ``CameraBatch``.
FRONT_CAMERA = CAMERA_CHANNELS.index("CAM_FRONT")


def _norm(channels: int) -> nn.GroupNorm:
    return nn.GroupNorm(min(32, channels), channels)


class EgoInstance(nn.Module):
    """Front-camera coarsest FPN level -> ego feature (B, D).

    Args:
        channels: D, the FPN width and the output width.
    """

    def __init__(self, channels: int) -> None:
        super().__init__()
        self.layers = nn.Sequential(
            nn.Conv2d(channels, channels, 3, stride=1, padding=1), _norm(channels),
            nn.Conv2d(channels, channels, 3, stride=2, padding=1), _norm(channels), nn.ReLU(),
            nn.AdaptiveAvgPool2d(1),
        )

    def forward(self, pyramid: Sequence[Tensor], camera_mask: Tensor) -> Tensor:
        """``pyramid``: FPN levels (B, V, D, H_l, W_l), finest first (the last is read);
        ``camera_mask`` (B, V) bool. Returns (B, D), zero where the front camera is missing."""
        front = pyramid[-1][:, FRONT_CAMERA]  # (B, D, H, W) stride 32
        feature = self.layers(front).flatten(1)  # (B, D)
        return feature * camera_mask[:, FRONT_CAMERA, None].to(feature.dtype)

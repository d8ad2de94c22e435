"""Where the SparseDrive golden data lives, and the detection anchor encoder the motion head needs.

The data (``scripts/`` generator, issue #24 item 6) sits in ``tests/data/sparsedrive/``;
``STABLEDRIVE_SPARSEDRIVE_GOLDEN`` points elsewhere (e.g. the folder the generator writes to
before the files are committed). ``BoxAnchorEncoder`` is a test-side stand-in for the detection
head's anchor encoder (upstream ``SparseBox3DEncoder`` in its decoupled "cat" form), built from
its checkpoint keys, so the motion head can be checked on recorded detection outputs alone.
"""

from __future__ import annotations

import os
from collections.abc import Mapping
from pathlib import Path

import torch
from torch import Tensor, nn

from stabledrive.models.sparsedrive.motion_blocks import linear_relu_norm

GOLDEN_ENV = "STABLEDRIVE_SPARSEDRIVE_GOLDEN"
MOTION_PREFIX = "head.motion_plan_head."
ENCODER_PREFIX = "head.det_head.anchor_encoder."


def golden_folder() -> Path:
    """The folder holding the SparseDrive golden files."""
    default = Path(__file__).resolve().parents[1] / "data" / "sparsedrive"
    return Path(os.environ.get(GOLDEN_ENV, default))


class BoxAnchorEncoder(nn.Module):
    """Anchors (..., 11) -> (..., sum of widths): position, size, (sin, cos) yaw and velocity
    parts, each ``num_norms`` x (Linear, ReLU, LayerNorm), concatenated."""

    def __init__(self, widths: tuple[int, int, int, int], num_norms: int = 4) -> None:
        super().__init__()
        self.pos_fc = nn.Sequential(*linear_relu_norm(widths[0], 1, num_norms, 3))
        self.size_fc = nn.Sequential(*linear_relu_norm(widths[1], 1, num_norms, 3))
        self.yaw_fc = nn.Sequential(*linear_relu_norm(widths[2], 1, num_norms, 2))
        self.vel_fc = nn.Sequential(*linear_relu_norm(widths[3], 1, num_norms, 3))

    def forward(self, anchors: Tensor) -> Tensor:
        return torch.cat([self.pos_fc(anchors[..., 0:3]), self.size_fc(anchors[..., 3:6]),
                          self.yaw_fc(anchors[..., [6, 7]]), self.vel_fc(anchors[..., 8:11])],
                         dim=-1)

    @classmethod
    def from_checkpoint(cls, state: Mapping[str, Tensor]) -> BoxAnchorEncoder:
        """The encoder of an mmcv SparseDrive state dict (``head.det_head.anchor_encoder.*``)."""
        sub = {k[len(ENCODER_PREFIX):]: v for k, v in state.items()
               if k.startswith(ENCODER_PREFIX)}
        widths = tuple(int(sub[f"{part}.0.weight"].shape[0])
                       for part in ("pos_fc", "size_fc", "yaw_fc", "vel_fc"))
        num_norms = sum(1 for k in sub if k.startswith("pos_fc.") and k.endswith(".bias")) // 2
        encoder = cls(widths, num_norms)  # type: ignore[arg-type]
        encoder.load_state_dict(sub, strict=True)
        return encoder.eval()

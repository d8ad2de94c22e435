"""Where the SparseDrive golden data lives, and how the tests rebuild its model and inputs.

The data (``scripts/sparsedrive_golden.py``, issue #24 item 6) sits in ``tests/data/sparsedrive/``;
``STABLEDRIVE_SPARSEDRIVE_GOLDEN`` points elsewhere (e.g. the folder the generator writes to
before the files are committed). The reduced model is our own, with upstream's weights through
``stabledrive ckpt import``; the images are rebuilt by our camera data path from the bundled
JPEGs, as the generator did (checked by their sha256).
"""

from __future__ import annotations

import copy
import hashlib
import os
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from stabledrive.checkpoint import load_checkpoint
from stabledrive.cli import main
from stabledrive.config import CameraInputConfig
from stabledrive.models.sparsedrive.aggregation import DeformableFeatureAggregation
from stabledrive.models.sparsedrive.checkpoint_import import sparsedrive_from_checkpoint
from stabledrive.models.sparsedrive.head import FrameInputs
from stabledrive.models.sparsedrive.model import SparseDrive

GOLDEN_ENV = "STABLEDRIVE_SPARSEDRIVE_GOLDEN"
MOTION_PREFIX = "head.motion_plan_head."
IMAGE_HEIGHT, IMAGE_WIDTH = 64, 176


def golden_folder() -> Path:
    """The folder holding the SparseDrive golden files."""
    default = Path(__file__).resolve().parents[1] / "data" / "sparsedrive"
    return Path(os.environ.get(GOLDEN_ENV, default))


def imported_model(weights: Path, folder: Path) -> SparseDrive:
    """The reduced model with the golden weights, through ``stabledrive ckpt import``."""
    out = folder / "reduced.pt"
    assert main(["ckpt", "import", "--from", "sparsedrive", str(weights), "--variant",
                 "reduced", "--out", str(out)]) == 0
    return sparsedrive_from_checkpoint(load_checkpoint(out)).eval()


def frame_images(mini_cache: Any, dataroot: Path, frames: list[dict[str, Any]]
                 ) -> list[torch.Tensor]:
    """The golden frames' (1, Ncam, 3, H, W) image tensors, rebuilt from the bundled JPEGs."""
    from stabledrive.data.camera_dataset import CameraDataset

    dataset = CameraDataset(mini_cache, CameraInputConfig(image_width=IMAGE_WIDTH,
                                                          image_height=IMAGE_HEIGHT),
                            dataroot=dataroot)
    images = []
    for frame in frames:
        item = dataset[int(frame["cache_index"])]
        tensor = item.cameras.images.contiguous()
        assert hashlib.sha256(tensor.numpy().tobytes()).hexdigest() == frame["image_sha256"], (
            "our camera pipeline no longer builds the golden input images")
        images.append(tensor)
    return images


def frame_inputs(reference: dict[str, np.ndarray], index: int) -> FrameInputs:
    """Frame ``index``'s recorded head inputs (projections, image size, time, pose, command)."""
    def array(name: str) -> torch.Tensor:
        return torch.from_numpy(np.asarray(reference[f"frame{index}/input/{name}"]))

    return FrameInputs(projection_mat=array("projection_mat"), image_wh=array("image_wh"),
                       timestamp=array("timestamp").double(),
                       global_from_lidar=array("img_metas/T_global")[None].double(),
                       lidar_from_global=array("img_metas/T_global_inv")[None].double(),
                       command=array("gt_ego_fut_cmd"))


# fp32 through a ResNet-50, 6 decoder layers and 3 frames; the bound is the 1e-4.
RELATIVE = 1e-4


def assert_close(ours: torch.Tensor, theirs: np.ndarray, name: str) -> None:
    """Equal to ``RELATIVE`` of the reference's magnitude (elementwise, plus that fraction of the
    array's largest value for entries near zero)."""
    expected = torch.from_numpy(np.asarray(theirs)).to(ours.dtype)
    scale = float(expected.abs().max()) if expected.numel() else 0.0
    torch.testing.assert_close(ours.detach(), expected, rtol=RELATIVE, atol=RELATIVE * scale,
                               msg=lambda message: f"{name}: {message}")


def training_copy(model: SparseDrive) -> SparseDrive:
    """A train-mode copy (BatchNorm on batch statistics) with every dropout off, as the golden
    step ran."""
    trained = copy.deepcopy(model).train()
    for module in trained.modules():
        if isinstance(module, nn.Dropout):
            module.p = 0.0
        elif isinstance(module, nn.MultiheadAttention):
            module.dropout = 0.0
        elif isinstance(module, DeformableFeatureAggregation):
            module.attn_drop = 0.0
    return trained

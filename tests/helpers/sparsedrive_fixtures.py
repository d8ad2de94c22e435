"""Session fixtures of the SparseDrive golden tests (a pytest plugin of tests/conftest.py): the
recorded data, the reduced model with upstream's weights (built once) and the rebuilt images."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch
from helpers.sparsedrive_golden import frame_images, golden_folder, imported_model

from stabledrive.models.sparsedrive.model import SparseDrive


def require(path: Path) -> Path:
    if not path.exists():
        pytest.skip(f"{path} is absent (written by scripts/sparsedrive_golden.py)")
    return path


@pytest.fixture(scope="session")
def golden_reference() -> dict[str, np.ndarray]:
    """``reduced_stage2_outputs.npz``: upstream's recorded inputs, outputs and states."""
    with np.load(require(golden_folder() / "reduced_stage2_outputs.npz")) as arrays:
        return dict(arrays)


@pytest.fixture(scope="session")
def golden_frames() -> list[dict[str, Any]]:
    """The recorded frames' index (cache index, image sha256) from the JSON."""
    index = require(golden_folder() / "reduced_stage2_outputs.json")
    return json.loads(index.read_text())["frames"]


@pytest.fixture(scope="session")
def golden_state_dict() -> dict[str, torch.Tensor]:
    """The reduced upstream model's weights (mmcv state dict)."""
    weights = require(golden_folder() / "reduced_stage2.pth")
    return torch.load(weights, map_location="cpu", weights_only=True)["state_dict"]


@pytest.fixture(scope="session")
def golden_model(tmp_path_factory: pytest.TempPathFactory) -> SparseDrive:
    """Our reduced SparseDrive with the golden weights (eval mode; tests must not change it)."""
    weights = require(golden_folder() / "reduced_stage2.pth")
    return imported_model(weights, tmp_path_factory.mktemp("sparsedrive_golden"))


@pytest.fixture(scope="session")
def golden_images(golden_frames: list[dict[str, Any]], mini_cache: Any, dataroot: Path
                  ) -> list[torch.Tensor]:
    """The three frames' (1, Ncam, 3, H, W) images, rebuilt from the bundled JPEGs."""
    return frame_images(mini_cache, dataroot, golden_frames)


@pytest.fixture(scope="session")
def golden_front_maps(golden_model: SparseDrive, golden_images: list[torch.Tensor]
                      ) -> list[torch.Tensor]:
    """Per frame, the front camera's stride-32 FPN map (1, D, h, w) the ego instance is encoded
    from: our backbone + FPN equal upstream's on these images (the golden FPN statistics)."""
    with torch.no_grad():
        return [golden_model.extract_feat(images)[-1][:, 0] for images in golden_images]

"""Our paper-size SparseDrive has upstream's state dict, key for key and shape for shape.

The reference is ``tests/data/sparsedrive/stage{1,2}_state_shapes.json``, written by
``scripts/sparsedrive_golden.py`` from upstream's own classes and configs. The motion-planning
keys of stage 2 (``head.motion_plan_head.*``) belong to that head's own test; here every other
key is checked.
"""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch

from stabledrive.config import replace
from stabledrive.config.sparsedrive import SparseDriveConfig
from stabledrive.models.sparsedrive.model import SparseDrive

DATA = Path(__file__).resolve().parents[2] / "data" / "sparsedrive"
MOTION_PREFIX = "head.motion_plan_head."


def reference_shapes(stage: int) -> dict[str, list[int]]:
    path = DATA / f"stage{stage}_state_shapes.json"
    if not path.exists():
        pytest.skip(f"{path} is absent (written by scripts/sparsedrive_golden.py)")
    reference = json.loads(path.read_text())["state_dict"]
    return {key: entry["shape"] for key, entry in reference.items()
            if not key.startswith(MOTION_PREFIX)}


def perception_model(config: SparseDriveConfig) -> SparseDrive:
    # The meta device: shapes without memory or initialisation (85 M parameters).
    with torch.device("meta"):
        return SparseDrive(replace(config, with_motion_plan=False))


@pytest.mark.parametrize("stage", [1, 2])
def test_keys_and_shapes_equal_upstream(stage: int) -> None:
    reference = reference_shapes(stage)
    config = SparseDriveConfig.stage1() if stage == 1 else SparseDriveConfig.stage2()
    ours = {key: list(value.shape)
            for key, value in perception_model(config).state_dict().items()}
    assert sorted(set(reference) - set(ours)) == []
    assert sorted(set(ours) - set(reference)) == []
    assert {key: shape for key, shape in ours.items() if reference[key] != shape} == {}


def test_parameter_count_per_part_of_stage1() -> None:
    """75,675,882 parameters as upstream's file says; the split per part documents the model."""
    path = DATA / "stage1_state_shapes.json"
    if not path.exists():
        pytest.skip(f"{path} is absent")
    model = perception_model(SparseDriveConfig.stage1())
    parts = {name: sum(p.numel() for p in module.parameters())
             for name, module in [("img_backbone", model.img_backbone),
                                  ("img_neck", model.img_neck),
                                  ("depth_branch", model.depth_branch),
                                  ("det_head", model.head.det_head),
                                  ("map_head", model.head.map_head)]}
    assert parts == {"img_backbone": 23_508_032, "img_neck": 3_344_384, "depth_branch": 771,
                     "det_head": 21_303_045, "map_head": 27_519_650}
    assert sum(parts.values()) == json.loads(path.read_text())["num_parameters"]

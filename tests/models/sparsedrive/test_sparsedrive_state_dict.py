"""Our paper-size SparseDrive has upstream's state dict, key for key and shape for shape.

The reference is ``tests/data/sparsedrive/stage{1,2}_state_shapes.json``, written by
``scripts/sparsedrive_golden.py`` from upstream's own classes and configs (every parameter and
buffer, the motion-planning head's included).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import pytest
import torch

from stabledrive.config.sparsedrive import SparseDriveConfig
from stabledrive.models.sparsedrive.model import SparseDrive

DATA = Path(__file__).resolve().parents[2] / "data" / "sparsedrive"


def reference(stage: str) -> dict[str, Any]:
    path = DATA / f"stage{stage}_state_shapes.json"
    if not path.exists():
        pytest.skip(f"{path} is absent (written by scripts/sparsedrive_golden.py)")
    return json.loads(path.read_text())


def meta_model(config: SparseDriveConfig) -> SparseDrive:
    # The meta device: shapes without memory or initialisation (86 M parameters).
    with torch.device("meta"):
        return SparseDrive(config)


STAGES = {"1": SparseDriveConfig.stage1, "2": SparseDriveConfig.stage2,
          "2_6s": SparseDriveConfig.stage2_6s}


@pytest.mark.parametrize("stage", sorted(STAGES))
def test_keys_shapes_and_dtypes_equal_upstream(stage: str) -> None:
    expected = reference(stage)["state_dict"]
    ours = meta_model(STAGES[stage]()).state_dict()
    assert sorted(set(expected) - set(ours)) == []
    assert sorted(set(ours) - set(expected)) == []
    assert {key: list(value.shape) for key, value in ours.items()
            if expected[key]["shape"] != list(value.shape)} == {}
    assert {key: str(value.dtype) for key, value in ours.items()
            if f"torch.{expected[key]['dtype']}" != str(value.dtype)} == {}


def test_parameter_count_per_part_of_stage2() -> None:
    """86,142,365 parameters as upstream's file says; the split per part documents the model."""
    model = meta_model(SparseDriveConfig.stage2())
    parts = {name: sum(p.numel() for p in module.parameters())
             for name, module in model.named_children() if name != "head"}
    parts |= {name: sum(p.numel() for p in module.parameters())
              for name, module in model.head.named_children()}
    assert parts == {"img_backbone": 23_508_032, "img_neck": 3_344_384, "depth_branch": 771,
                     "det_head": 21_303_045, "map_head": 27_519_650,
                     "motion_plan_head": 10_466_483}
    assert sum(parts.values()) == reference("2")["num_parameters"]

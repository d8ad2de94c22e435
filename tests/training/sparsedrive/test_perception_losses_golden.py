"""The losses of one training step equal upstream's (golden train file): every detection and map
term; with the motion-planning head on our detection matches, all 41 terms and their sum; and
the gradient norm of every parameter after the backward pass of that sum."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch
from helpers.sparsedrive_fixtures import require
from helpers.sparsedrive_golden import frame_inputs, golden_folder, training_copy
from helpers.sparsedrive_train_targets import train_targets

from stabledrive.config.sparsedrive_losses import DetectionLossConfig, MapLossConfig
from stabledrive.config.sparsedrive_motion import MotionPlanningLossConfig
from stabledrive.models.sparsedrive.model import SparseDrive
from stabledrive.training.sparsedrive.detection_losses import detection_losses
from stabledrive.training.sparsedrive.map_losses import map_losses
from stabledrive.training.sparsedrive.motion_losses import motion_losses, planning_losses

RELATIVE_TOLERANCE = 1e-4
#: Our measurements: "losses" (term -> value) and "gradients" (parameter -> gradient norm).
Measured = dict[str, dict[str, float]]


@pytest.fixture(scope="module")
def train_golden() -> dict[str, Any]:
    with np.load(require(golden_folder() / "reduced_stage2_train.npz")) as arrays:
        losses = {name[len("loss/"):]: float(np.asarray(value).reshape(()))
                  for name, value in arrays.items() if name.startswith("loss/")}
        gradients = {name[len("grad_norm/"):]: float(value) for name, value in arrays.items()
                     if name.startswith("grad_norm/")}
    index = json.loads((golden_folder() / "reduced_stage2_train.json").read_text())
    return {"losses": losses, "gradients": gradients, "frame": index["frame"],
            "num_gt": index["num_gt"]}


@pytest.fixture(scope="module")
def our_losses(golden_model: SparseDrive, golden_images: list[torch.Tensor],
               golden_reference: dict[str, np.ndarray], train_golden: dict[str, Any],
               mini_cache: Any, dataroot: Path) -> Measured:
    """Our loss terms (and their sum) and the gradient norm of every parameter a gradient
    reached."""
    targets = train_targets(mini_cache, dataroot, int(train_golden["frame"]["cache_index"]))
    assert len(targets.labels) == train_golden["num_gt"]["boxes"]
    assert len(targets.map_labels) == train_golden["num_gt"]["map"]
    model = training_copy(golden_model)
    frame = frame_inputs(golden_reference, 0)
    features = model.extract_feat(golden_images[0])
    det, _ = model.head.det_head(features, frame, None)
    map_output, _ = model.head.map_head(features, frame, None)
    motion, _, _, _ = model.plan(features, frame, det, map_output, None)
    terms, matches = detection_losses(det, [targets.labels], [targets.boxes],
                                      DetectionLossConfig())
    terms |= map_losses(map_output, [targets.map_labels], [targets.map_orderings],
                        MapLossConfig())
    motion_cfg = MotionPlanningLossConfig()
    terms |= motion_losses(motion, matches, [targets.agent_increments], [targets.agent_mask],
                           motion_cfg)
    assert frame.command is not None
    terms |= planning_losses(motion, targets.ego_increments[None], targets.ego_mask[None],
                             frame.command, targets.ego_status[None], motion_cfg)
    total = torch.stack([value.sum() for value in terms.values()]).sum()
    total.backward()
    values = {name: float(value.detach()) for name, value in terms.items()}
    values["total"] = float(total.detach())
    gradients = {name: float(parameter.grad.norm()) for name, parameter
                 in model.named_parameters() if parameter.grad is not None}
    return {"losses": values, "gradients": gradients}


def assert_close(ours: dict[str, float], expected: dict[str, float]) -> None:
    """Every expected value within ``RELATIVE_TOLERANCE`` of ours (the worst one named)."""
    errors = {name: abs(ours[name] - value) / max(abs(value), 1e-12)
              for name, value in expected.items()}
    worst = max(errors, key=errors.__getitem__)
    assert errors[worst] <= RELATIVE_TOLERANCE, (
        f"{worst}: ours {ours[worst]:.8g}, upstream {expected[worst]:.8g}")


def test_every_detection_and_map_term_equals_upstream(our_losses: Measured,
                                                      train_golden: dict[str, Any]) -> None:
    expected = {name: value for name, value in train_golden["losses"].items()
                if name.startswith(("det_", "map_"))}
    assert len(expected) == 36
    assert_close(our_losses["losses"], expected)


def test_all_41_terms_and_their_sum_equal_upstream(our_losses: Measured,
                                                  train_golden: dict[str, Any]) -> None:
    expected = train_golden["losses"]
    assert sorted(our_losses["losses"]) == sorted(expected) and len(expected) == 42
    assert_close(our_losses["losses"], expected)


def test_every_gradient_norm_equals_upstream(our_losses: Measured,
                                             train_golden: dict[str, Any]) -> None:
    expected = train_golden["gradients"]
    assert sorted(our_losses["gradients"]) == sorted(expected) and len(expected) == 1142
    assert_close(our_losses["gradients"], expected)

"""``sparsedrive_losses`` on the golden train step: the model's own forward and the src targets
give upstream's 41 terms and their sum; broken targets do not."""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch
from helpers.sparsedrive_fixtures import require
from helpers.sparsedrive_golden import frame_inputs, golden_folder, training_copy
from helpers.sparsedrive_train_targets import train_targets

from stabledrive.config.sparsedrive_losses import SparseDriveLossConfig
from stabledrive.data.sparsedrive_targets import SparseDriveTargets, collate_targets
from stabledrive.models.sparsedrive.model import SparseDrive, SparseDriveOutput
from stabledrive.training.sparsedrive.total_loss import sparsedrive_losses, total_loss

RELATIVE_TOLERANCE = 1e-4
#: The golden train step's frame (``reduced_stage2_train.json``: scene-0916 keyframe 0).
GOLDEN_CACHE_INDEX = 363


@pytest.fixture(scope="module")
def golden_losses() -> dict[str, float]:
    """Upstream's 41 terms and ``total``."""
    with np.load(require(golden_folder() / "reduced_stage2_train.npz")) as arrays:
        return {name[len("loss/"):]: float(np.asarray(value).reshape(()))
                for name, value in arrays.items() if name.startswith("loss/")}


@pytest.fixture(scope="module")
def train_output(golden_model: SparseDrive, golden_images: list[torch.Tensor],
                 golden_reference: dict[str, np.ndarray]) -> SparseDriveOutput:
    """The train-mode forward of the golden step (dropout off, BatchNorm on the batch)."""
    model = training_copy(golden_model)
    with torch.no_grad():
        output, _ = model(golden_images[0], frame_inputs(golden_reference, 0))
    return output


@pytest.fixture(scope="module")
def targets(mini_cache: Any, dataroot: Path) -> SparseDriveTargets:
    return train_targets(mini_cache, dataroot, GOLDEN_CACHE_INDEX)


def relative_errors(terms: dict[str, torch.Tensor], expected: dict[str, float]
                    ) -> dict[str, float]:
    return {name: abs(float(terms[name]) - value) / max(abs(value), 1e-12)
            for name, value in expected.items()}


def test_every_term_and_the_sum_equal_upstream(train_output: SparseDriveOutput,
                                               targets: SparseDriveTargets,
                                               golden_losses: dict[str, float]) -> None:
    terms = sparsedrive_losses(train_output, [targets], SparseDriveLossConfig())
    expected = {name: value for name, value in golden_losses.items() if name != "total"}
    assert sorted(terms) == sorted(expected) and len(terms) == 41
    errors = relative_errors(terms, expected)
    worst = max(errors, key=errors.__getitem__)
    assert errors[worst] <= RELATIVE_TOLERANCE, (
        f"{worst}: ours {float(terms[worst])}, upstream {expected[worst]}")
    total = float(total_loss(terms))
    assert abs(total - golden_losses["total"]) <= RELATIVE_TOLERANCE * golden_losses["total"]
    collated = sparsedrive_losses(train_output, collate_targets([targets]),
                                  SparseDriveLossConfig())
    assert all(torch.equal(collated[name], terms[name]) for name in terms)


def swapped_rows(values: torch.Tensor, first: int, second: int) -> torch.Tensor:
    out = values.clone()
    out[[first, second]] = values[[second, first]]
    return out


def broken(targets: SparseDriveTargets, kind: str) -> SparseDriveTargets:
    """``targets`` with one deliberate mistake."""
    if kind == "box_size":  # length and width trade places (upstream's stored order matters)
        boxes = targets.boxes.clone()
        boxes[:, [3, 4]] = targets.boxes[:, [4, 3]]
        return dataclasses.replace(targets, boxes=boxes)
    if kind == "agent_futures":  # two agents' futures trade places
        moving = torch.argsort(targets.agent_increments.abs().sum(dim=(1, 2)), descending=True)
        first, second = int(moving[0]), int(moving[-1])
        return dataclasses.replace(
            targets, agent_increments=swapped_rows(targets.agent_increments, first, second),
            agent_mask=swapped_rows(targets.agent_mask, first, second))
    if kind == "map_labels":  # two elements of different classes trade labels
        labels = targets.map_labels
        second = int(torch.nonzero(labels != labels[0])[0])
        return dataclasses.replace(targets, map_labels=swapped_rows(labels, 0, second))
    assert kind == "ego_future"  # the ego's steps in reverse order
    return dataclasses.replace(targets, ego_increments=targets.ego_increments.flip(0) * 2.0)


@pytest.mark.parametrize(("kind", "prefix"), [("box_size", "det_loss_box"),
                                              ("agent_futures", "motion_loss_reg"),
                                              ("map_labels", "map_loss_cls"),
                                              ("ego_future", "planning_loss_reg")])
def test_a_broken_target_moves_its_terms_off_upstream(
        train_output: SparseDriveOutput, targets: SparseDriveTargets,
        golden_losses: dict[str, float], kind: str, prefix: str) -> None:
    terms = sparsedrive_losses(train_output, [broken(targets, kind)], SparseDriveLossConfig())
    expected = {name: value for name, value in golden_losses.items() if name.startswith(prefix)}
    assert expected and max(relative_errors(terms, expected).values()) > 30 * RELATIVE_TOLERANCE


def test_a_stage1_output_gives_only_perception_terms(train_output: SparseDriveOutput,
                                                     targets: SparseDriveTargets) -> None:
    terms = sparsedrive_losses(dataclasses.replace(train_output, motion=None), [targets],
                               SparseDriveLossConfig())
    assert len(terms) == 36 and all(name.startswith(("det_", "map_")) for name in terms)


def test_mismatched_targets_are_refused(train_output: SparseDriveOutput,
                                        targets: SparseDriveTargets) -> None:
    with pytest.raises(ValueError, match="2 samples of targets for a model output of batch "
                                         "size 1"):
        sparsedrive_losses(train_output, [targets, targets], SparseDriveLossConfig())
    longer = dataclasses.replace(targets, ego_increments=targets.ego_increments.repeat(2, 1),
                                 ego_mask=targets.ego_mask.repeat(2))
    with pytest.raises(ValueError, match="ego_steps=6"):
        sparsedrive_losses(train_output, [longer], SparseDriveLossConfig())

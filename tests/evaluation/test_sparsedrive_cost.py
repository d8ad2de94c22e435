"""The cost of an imported SparseDrive checkpoint's cycle, whole and per part (issue #24), on the
reduced golden model at 192 x 64 (the smallest size its ego pooling takes; the paper-size cycle
is measured by hand: minutes on a CPU)."""

from __future__ import annotations

from pathlib import Path

import pytest
from helpers.sparsedrive_golden import golden_folder

from stabledrive.cli import main
from stabledrive.evaluation.cost import CycleCost
from stabledrive.evaluation.sparsedrive_cost import (is_sparsedrive_checkpoint,
                                                     sparsedrive_cycle_cost)
from stabledrive.models.sparsedrive.checkpoint_import import (SparseDriveVariant,
                                                              import_sparsedrive)

PARTS = ["backbone", "neck", "detection head", "map head", "motion-planning head"]


@pytest.fixture(scope="module")
def reduced_checkpoint() -> dict[str, object]:
    weights = golden_folder() / "reduced_stage2.pth"
    if not weights.exists():
        pytest.skip(f"{weights} is absent (written by scripts/sparsedrive_golden.py)")
    return import_sparsedrive(weights, SparseDriveVariant.REDUCED)


def test_the_parts_add_up_to_the_cycle(reduced_checkpoint) -> None:
    assert is_sparsedrive_checkpoint(reduced_checkpoint)
    cost = sparsedrive_cycle_cost("reduced", reduced_checkpoint, (192, 64), warmup=0, repeats=1)
    assert [part.name for part in cost.parts] == PARTS
    assert cost.image_size == (192, 64)
    # The depth branch is training-only: neither in the cycle nor in a part.
    assert sum(part.parameters for part in cost.parts) == cost.cycle.parameters
    assert sum(part.flops for part in cost.parts) == cost.cycle.flops > 0
    assert all(part.latency_ms > 0 for part in cost.parts)
    assert CycleCost.from_dict(cost.to_dict()) == cost  # what `cost --json` writes


def test_the_cli_refuses_an_image_size_off_the_stride(tmp_path: Path, capsys) -> None:
    assert main(["cost", str(tmp_path / "x.pt"), "--image-size", "100x64"]) != 0
    assert "--image-size must be WxH with positive multiples of 32" in capsys.readouterr().err


def test_an_imported_checkpoint_that_does_not_fit_its_config_is_named_in_one_line(
        reduced_checkpoint, tmp_path: Path, capsys) -> None:
    from stabledrive.checkpoint import save_checkpoint

    planner = dict(reduced_checkpoint["planner"])
    name = "head.det_head.instance_bank.anchor"
    planner[name] = planner[name][:-1]
    path = tmp_path / "cut.pt"
    save_checkpoint(path, {**reduced_checkpoint, "planner": planner})
    assert main(["cost", str(path), "--image-size", "192x64", "--warmup", "0",
                 "--repeats", "1"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1
    assert f"checkpoint {path}" in err and name in err and "of another shape" in err

"""``ckpt import --from sparsedrive``: an upstream (mmcv) file maps onto our model or is refused."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from stabledrive.checkpoint import CheckpointError, load_checkpoint, save_checkpoint
from stabledrive.cli import main
from stabledrive.config import replace
from stabledrive.config.sparsedrive import SparseDriveConfig
from stabledrive.models.sparsedrive.checkpoint_import import (import_sparsedrive,
                                                              sparsedrive_from_checkpoint)
from stabledrive.models.sparsedrive.model import SparseDrive

SMALL = replace(SparseDriveConfig.reduced(), with_motion_plan=False)


def upstream_file(path: Path, state: dict[str, torch.Tensor]) -> Path:
    """An mmcv-style checkpoint: state dict + a meta with numpy values (as mmcv writes)."""
    meta = {"mmdet_version": "2.28.2", "epoch": np.int64(100), "config": "model = dict()"}
    torch.save({"state_dict": state, "meta": meta}, path)
    return path


def test_an_upstream_file_round_trips_into_an_equal_model(tmp_path: Path) -> None:
    torch.manual_seed(0)
    source = SparseDrive(SMALL)
    state = {name: tensor + 0.01 * torch.randn_like(tensor) if tensor.is_floating_point()
             else tensor + 3 for name, tensor in source.state_dict().items()}
    path = upstream_file(tmp_path / "upstream.pth", state)
    payload = import_sparsedrive(path, config=SMALL)
    save_checkpoint(tmp_path / "ours.pt", payload)
    model = sparsedrive_from_checkpoint(load_checkpoint(tmp_path / "ours.pt"))
    loaded = model.state_dict()
    assert loaded.keys() == state.keys()
    assert all(torch.equal(loaded[name], state[name]) for name in state)
    extra = load_checkpoint(tmp_path / "ours.pt")["extra"]["import"]
    assert extra["upstream_meta"]["epoch"] == 100 and extra["num_tensors"] == len(state)


def test_unmapped_and_misshaped_keys_are_refused_in_one_line(tmp_path: Path) -> None:
    state = dict(SparseDrive(SMALL).state_dict())
    state["head.det_head.unknown.weight"] = torch.zeros(1)
    state["img_neck.fpn_convs.0.conv.bias"] = torch.zeros(3)
    del state["img_backbone.conv1.weight"]
    path = upstream_file(tmp_path / "bad.pth", state)
    with pytest.raises(CheckpointError) as caught:
        import_sparsedrive(path, config=SMALL)
    message = str(caught.value)
    assert "\n" not in message
    assert "unmapped (1): ['head.det_head.unknown.weight']" in message
    assert "missing (1): ['img_backbone.conv1.weight']" in message
    assert "shape mismatch (1): ['img_neck.fpn_convs.0.conv.bias (3,) != (32,)']" in message


def test_the_cli_refuses_a_file_of_another_configuration(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    path = upstream_file(tmp_path / "small.pth", dict(SparseDrive(SMALL).state_dict()))
    out = tmp_path / "out.pt"
    assert main(["ckpt", "import", "--from", "sparsedrive", str(path), "--variant", "stage1",
                 "--out", str(out)]) == 2
    error = capsys.readouterr().err.strip()
    assert len(error.splitlines()) == 1
    assert "shape mismatch" in error and "and " in error and "more" in error
    assert not out.exists()


def test_a_3s_stage2_file_loads_into_the_6s_model_with_the_rest_listed(tmp_path: Path) -> None:
    three_s = SparseDriveConfig.reduced()
    six_s = replace(three_s, motion=replace(three_s.motion, ego_steps=12))
    torch.manual_seed(0)
    state = dict(SparseDrive(three_s).state_dict())
    path = upstream_file(tmp_path / "stage2_3s.pth", state)
    payload = import_sparsedrive(path, config=six_s, partial=True)
    loaded = payload["planner"]
    assert isinstance(loaded, dict) and loaded.keys() == state.keys()
    changed = sorted(name for name in state if loaded[name].shape != state[name].shape)
    # Only the plan regression's last layer depends on the horizon (6 -> 12 steps x 2).
    assert changed and all("plan_reg_branch" in name for name in changed), changed
    assert all(torch.equal(loaded[name], state[name]) for name in state if name not in changed)
    record = payload["extra"]["import"]  # type: ignore[index]
    assert [entry.split(" ")[0] for entry in record["reinitialised"]] == changed

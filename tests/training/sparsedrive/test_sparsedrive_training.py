"""The SparseDrive planner's training stages on the bundled scene-0916 images (sparsedrive-smoke).

The base stage starts from upstream's golden reduced weights (every tensor whose shape fits the
6 s head, the rest fresh), saved as an imported checkpoint; the later stages start from it.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch
from helpers.killed_runs import kill_after_first_checkpoint

from stabledrive.checkpoint import load_checkpoint
from stabledrive.checkpoint.io import save_checkpoint
from stabledrive.checkpoint.partial_load import load_matching
from stabledrive.config import get_preset, to_dict, with_overrides
from stabledrive.models.sparsedrive.planner import SparseDrivePlanner
from stabledrive.training import run_state
from stabledrive.training.run import config_for_stage, train
from stabledrive.training.step_log import read_log

pytestmark = pytest.mark.slow
STEPS = 2


def smoke_config(stage: str, steps: int = STEPS, *overrides: str) -> Any:
    cfg = get_preset("sparsedrive-smoke")
    cfg = with_overrides(cfg, [f"train.steps={steps}", "train.checkpoint_every=1",
                               "train.log_every=1", *overrides])
    return config_for_stage(cfg, stage)


@pytest.fixture(scope="module")
def imported(tmp_path_factory: pytest.TempPathFactory,
             golden_state_dict: dict[str, torch.Tensor]) -> Path:
    """Upstream's golden weights in the smoke model, as ``ckpt import`` would write them."""
    cfg = smoke_config("base")
    torch.manual_seed(0)
    model = SparseDrivePlanner(cfg.sparsedrive, cfg.model)
    report = load_matching(model, golden_state_dict)
    assert report.reinitialised, "the 6 s head's regression and the smoke bank sizes differ"
    path = tmp_path_factory.mktemp("imported") / "imported.pt"
    weights = {k: v for k, v in model.state_dict().items() if not k.startswith("memory.")}
    save_checkpoint(path, {"config": {"sparsedrive": to_dict(cfg.sparsedrive)},
                           "stage": "base", "step": 0, "planner": weights})
    return path


@pytest.fixture(scope="module")
def base_run(tmp_path_factory: pytest.TempPathFactory, mini_cache: Any, imported: Path) -> Any:
    out = tmp_path_factory.mktemp("base")
    return train(smoke_config("base"), "base", mini_cache, out, init=imported,
                 split=["scene-0916"], show_progress=False), out


def test_base_trains_every_upstream_loss_and_writes_a_planner_checkpoint(base_run: Any) -> None:
    result, out = base_run
    assert result.step == STEPS
    checkpoint = load_checkpoint(result.checkpoint)
    assert any(k.startswith("head.motion_plan_head.") for k in checkpoint["planner"])
    header = (out / "train_log.csv").read_text().splitlines()[0].split(",")
    for term in ("det_loss_cls_0", "det_loss_box_5", "map_loss_line_0", "motion_loss_reg_0",
                 "planning_loss_cls_0", "planning_loss_reg_0"):
        assert term in header, term
    assert result.first_loss is not None and torch.isfinite(torch.tensor(result.last_loss))


def test_a_killed_run_resumes_to_the_uninterrupted_one(tmp_path: Path, mini_cache: Any,
                                                       imported: Path, base_run: Any,
                                                       monkeypatch: pytest.MonkeyPatch) -> None:
    straight, _ = base_run
    cfg, out = smoke_config("base"), tmp_path / "resumed"
    kill_after_first_checkpoint(monkeypatch, run_state, lambda: train(
        cfg, "base", mini_cache, out, init=imported, split=["scene-0916"], show_progress=False))
    resumed = train(cfg, "base", mini_cache, out, init=imported, split=["scene-0916"],
                    show_progress=False)
    assert resumed.resumed_from == 1 and resumed.step == STEPS
    a, b = load_checkpoint(straight.checkpoint), load_checkpoint(resumed.checkpoint)
    for name, value in a["planner"].items():
        assert torch.equal(b["planner"][name], value), name
    mine, theirs = a["scheduler"]["data"][0], b["scheduler"]["data"][0]
    for name, value in mine["memory"].items():
        assert torch.equal(theirs["memory"][name], value), name
    for head in ("det", "map", "motion"):
        for name, value in mine["sparsedrive"][0][head].items():
            other = theirs["sparsedrive"][0][head][name]
            assert (torch.equal(other, value) if isinstance(value, torch.Tensor)
                    else other == value), (head, name)
    np.testing.assert_array_equal(read_log(straight.log)["loss"], read_log(resumed.log)["loss"])


def test_msts_trains_the_scaffold_on_the_planner_and_smm_reads_history(
        tmp_path: Path, mini_cache: Any, base_run: Any) -> None:
    result, _ = base_run
    msts = train(smoke_config("msts"), "msts", mini_cache, tmp_path / "msts",
                 init=result.checkpoint, split=["scene-0916"], show_progress=False)
    checkpoint = load_checkpoint(msts.checkpoint)
    assert checkpoint["scaffold"], "the msts checkpoint keeps the scaffold's weights"
    assert any(k.startswith("memory.") for k in checkpoint["planner"])
    header = (tmp_path / "msts" / "train_log.csv").read_text().splitlines()
    columns = header[0].split(",")
    for term in ("phase", "far", "long", "planning_loss_reg_0"):
        assert term in columns, term
    history = [float(row.split(",")[columns.index("history_valid")]) for row in header[1:]]
    assert history[0] == 0.0 and max(history[1:]) == 1.0


def test_two_rows_per_rank_each_carry_their_own_instances(tmp_path: Path, mini_cache: Any,
                                                          imported: Path) -> None:
    cfg = smoke_config("base", 2, "train.batch_size=2")
    result = train(cfg, "base", mini_cache, tmp_path, init=imported, split=["scene-0916"],
                   show_progress=False)
    rows = load_checkpoint(result.checkpoint)["scheduler"]["data"][0]["sparsedrive"]
    assert len(rows) == 2 and all(row is not None for row in rows)
    # Two segments of scene-0916: the rows carry different frames' instances.
    assert not torch.equal(rows[0]["det"]["timestamp"], rows[1]["det"]["timestamp"])


def test_a_trained_and_an_imported_checkpoint_play_through_the_runner(
        mini_cache: Any, imported: Path, base_run: Any) -> None:
    from stabledrive.models.loading import load_planner
    from stabledrive.models.runner import run_sequential
    from stabledrive.models.sparsedrive.planner import SparseDriveCyclePlanner

    from stabledrive.data.camera_dataset import CameraDataset

    frames = np.flatnonzero(mini_cache.arrays["scene_name"] == "scene-0916")[:3]
    result, _ = base_run
    # An imported file says nothing of its images (704 x 256 by default): the smoke size here.
    items = CameraDataset(mini_cache, smoke_config("base").perception.images, train=False)
    for checkpoint in (result.checkpoint, imported):
        loaded = load_planner(checkpoint)
        assert isinstance(loaded.planner, SparseDriveCyclePlanner)
        run = run_sequential(loaded.planner, mini_cache, frames, batch_rows=2, progress=False,
                             camera_items=items)
        assert np.isfinite(run.plans).all() and run.plans.shape == (3, 12, 2)
        assert run.history_valid.tolist() == [False, True, True]
        perceived = run.perception
        assert perceived is not None
        assert perceived.detection_valid.tolist() == [False, True, True]
        assert (np.diff(perceived.box_score, axis=1) <= 0).all()  # best first
        assert np.isfinite(perceived.map_points).all()


def test_a_zero_step_stage_writes_its_initial_weights(tmp_path: Path, mini_cache: Any,
                                                      base_run: Any) -> None:
    result, _ = base_run
    zero = train(smoke_config("smm-init", 0), "smm-init", mini_cache, tmp_path,
                 init=result.checkpoint, split=["scene-0916"], show_progress=False)
    weights = load_checkpoint(zero.checkpoint)["planner"]
    base = load_checkpoint(result.checkpoint)["planner"]
    assert zero.step == 0 and set(weights) - set(base) == {
        name for name in weights if name.startswith("memory.")}
    assert all(torch.equal(weights[name], value) for name, value in base.items())

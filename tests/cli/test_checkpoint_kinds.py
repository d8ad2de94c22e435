"""Checkpoints say what they are (issue #23 item 5): a perception-stage checkpoint is scored as
a detector, refused as a planner or an oracle ``--init`` with its stage named, and ``ckpt
retire`` refuses a checkpoint that has no scaffold, naming the file."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from helpers.camera_checkpoints import (CONFIG, save_camera_checkpoint, save_oracle_checkpoint,
                                        save_perception_checkpoint)
from stabledrive.checkpoint import CheckpointError, Stage
from stabledrive.cli import main
from stabledrive.config import MINI_CPU, replace
from stabledrive.models.loading import load_planner

pytest.importorskip("torchvision")


def test_a_perception_checkpoint_is_not_a_planner(tmp_path: Path) -> None:
    path = save_perception_checkpoint(tmp_path / "perception.pt")
    with pytest.raises(CheckpointError, match=r"perception\.pt: a perception-stage checkpoint"):
        load_planner(path)


def test_eval_scores_a_perception_checkpoint_as_a_detector(
        tmp_path: Path, mini_cache_dir: Path, capsys: pytest.CaptureFixture[str]) -> None:
    path = save_perception_checkpoint(tmp_path / "perception.pt")
    out = tmp_path / "eval"
    # scene-0061 has one keyframe with all six images: one detector forward.
    assert main(["eval", "--cache", str(mini_cache_dir), "--split", "scene-0061",
                 "--checkpoint", str(path), "--out", str(out), "--no-progress"]) == 0
    said = capsys.readouterr().out
    assert "perception-stage checkpoint (no planner" in said
    assert "detection on scene-0061 (1 samples with images" in said
    assert "mean_ap" in json.loads((out / "detection.json").read_text())
    assert (out / "detection.md").is_file() and not (out / "metrics.json").exists()


def test_eval_refuses_planner_options_for_a_perception_checkpoint(
        tmp_path: Path, mini_cache_dir: Path, capsys: pytest.CaptureFixture[str]) -> None:
    path = save_perception_checkpoint(tmp_path / "perception.pt")
    assert main(["eval", "--cache", str(mini_cache_dir), "--split", "scene-0061",
                 "--checkpoint", str(path), "--scaffold-on", "--out",
                 str(tmp_path / "eval")]) == 2
    assert "perception-stage checkpoint (no planner): --scaffold-on" in capsys.readouterr().err


def test_oracle_init_from_a_perception_checkpoint_names_its_stage(
        tmp_path: Path, mini_cache_dir: Path) -> None:
    from stabledrive.training.run import config_for_stage, train

    path = save_perception_checkpoint(tmp_path / "perception.pt")
    cfg = config_for_stage(replace(MINI_CPU, train=replace(MINI_CPU.train, steps=1)), "smm")
    with pytest.raises(ValueError, match=r"perception-stage checkpoint.*'base' stage starts"):
        train(cfg, "smm", mini_cache_dir, tmp_path / "run", init=path, show_progress=False)


def test_oracle_init_from_a_camera_planner_is_refused(tmp_path: Path,
                                                      mini_cache_dir: Path) -> None:
    from stabledrive.training.run import config_for_stage, train

    path = save_camera_checkpoint(tmp_path / "camera.pt", CONFIG, stage=Stage.BASE)
    cfg = config_for_stage(replace(MINI_CPU, train=replace(MINI_CPU.train, steps=1)), "smm")
    with pytest.raises(ValueError, match=r"camera planner checkpoint .* cannot start an oracle"):
        train(cfg, "smm", mini_cache_dir, tmp_path / "run", init=path, show_progress=False)


def test_ckpt_retire_without_a_scaffold_is_refused_naming_the_file(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    path = save_oracle_checkpoint(tmp_path / "base.pt")
    out = tmp_path / "retired.pt"
    assert main(["ckpt", "retire", str(path), "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert f"{path}: cannot retire: this 'base' checkpoint has no MSTS scaffold" in err
    assert not out.exists()

"""Checkpoints say what they are (issue #23 item 5): a perception-stage checkpoint is scored as
a detector, refused as a planner or an oracle ``--init`` with its stage named, and ``ckpt
retire`` refuses a checkpoint that has no scaffold, naming the file."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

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


def _count_loads(monkeypatch: pytest.MonkeyPatch, path: Path) -> list[object]:
    """Every ``torch.load`` of ``path`` from now on (the list grows)."""
    import torch

    loads: list[object] = []
    real_load = torch.load

    def counting_load(source: Any, *args: Any, **kwargs: Any) -> Any:
        if Path(str(source)) == path:
            loads.append(source)
        return real_load(source, *args, **kwargs)

    monkeypatch.setattr(torch, "load", counting_load)
    return loads


def test_eval_scores_a_perception_checkpoint_as_a_detector_and_a_map(
        tmp_path: Path, mini_cache_dir: Path, capsys: pytest.CaptureFixture[str],
        monkeypatch: pytest.MonkeyPatch) -> None:
    from stabledrive.data.cache import PlanningCache
    from stabledrive.data.map_expansion import map_source_for_cache
    from stabledrive.evaluation.perception import map_ground_truth
    from stabledrive.training.perception.loop import camera_indices

    path = save_perception_checkpoint(tmp_path / "perception.pt")
    out = tmp_path / "eval"
    loads = _count_loads(monkeypatch, path)
    # scene-0061 has one keyframe with all six images: one front-end forward.
    assert main(["eval", "--cache", str(mini_cache_dir), "--split", "scene-0061",
                 "--checkpoint", str(path), "--out", str(out), "--no-progress"]) == 0
    assert len(loads) == 1  # read once, the loaded dict passed down
    said = capsys.readouterr().out
    assert "perception-stage checkpoint (no planner" in said
    assert "detection on scene-0061 (1 samples with images" in said
    assert "map mAP" in said and "map.md" in said
    detection = json.loads((out / "detection.json").read_text())
    assert "mean_ap" in detection and detection["checkpoint"] == str(path)
    map_report = json.loads((out / "map.json").read_text())
    assert detection["map"]["mean_ap"] == map_report["mean_ap"]
    assert set(map_report["per_class"]) == set(CONFIG.perception.map.classes)
    assert map_report["num_samples"] == 1 and map_report["checkpoint"] == str(path)
    # Scored on the one image-bearing sample's map GT, with all M decoded polylines.
    cache = PlanningCache.open(mini_cache_dir)
    index = camera_indices(cache, "scene-0061")
    gt = map_ground_truth(cache, index, map_source_for_cache(cache), CONFIG.perception.map)
    counts = {cls: int((gt[0].labels == c).sum())
              for c, cls in enumerate(CONFIG.perception.map.classes)}
    assert sum(counts.values()) > 0
    assert {cls: v["num_gt"] for cls, v in map_report["per_class"].items()} == counts
    assert sum(v["num_predictions"] for v in map_report["per_class"].values()) == \
        CONFIG.perception.map.num_instances
    assert (out / "detection.md").is_file() and (out / "map.md").is_file()
    assert not (out / "metrics.json").exists()


def test_eval_reads_an_oracle_checkpoint_once(tmp_path: Path, mini_cache_dir: Path,
                                             monkeypatch: pytest.MonkeyPatch) -> None:
    path = save_oracle_checkpoint(tmp_path / "base.pt")
    loads = _count_loads(monkeypatch, path)
    assert main(["eval", "--cache", str(mini_cache_dir), "--checkpoint", str(path),
                 "--perception", "oracle", "--out", str(tmp_path / "eval"),
                 "--no-progress"]) == 0
    assert len(loads) == 1
    metrics = json.loads((tmp_path / "eval" / "metrics.json").read_text())
    assert metrics["checkpoint"] == str(path) and metrics["num_samples"] == 57


def test_cost_reads_an_oracle_checkpoint_once(tmp_path: Path, mini_cache_dir: Path,
                                             monkeypatch: pytest.MonkeyPatch,
                                             capsys: pytest.CaptureFixture[str]) -> None:
    path = save_oracle_checkpoint(tmp_path / "base.pt")
    loads = _count_loads(monkeypatch, path)
    assert main(["cost", str(path), "--cache", str(mini_cache_dir), "--warmup", "0",
                 "--repeats", "1"]) == 0
    assert len(loads) == 1  # read once, the loaded dict passed down
    assert "base" in capsys.readouterr().out  # the row is named for the file's stem


def test_cost_of_a_checkpoint_that_does_not_fit_its_config_names_the_file(
        tmp_path: Path, mini_cache_dir: Path, capsys: pytest.CaptureFixture[str]) -> None:
    import torch

    path = save_oracle_checkpoint(tmp_path / "base.pt")
    ckpt = torch.load(path, weights_only=True)
    name = next(n for n, t in ckpt["planner"].items() if t.dim() == 2 and n != "anchors")
    ckpt["planner"][name] = torch.zeros(3, 3)
    torch.save(ckpt, path)
    assert main(["cost", str(path), "--cache", str(mini_cache_dir), "--warmup", "0",
                 "--repeats", "1"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and f"checkpoint {path}: " in err, err
    assert "1 of another shape" in err, err


def test_eval_says_a_perception_checkpoint_without_a_map_head_has_no_map(
        tmp_path: Path, mini_cache_dir: Path, capsys: pytest.CaptureFixture[str]) -> None:
    import torch

    path = save_perception_checkpoint(tmp_path / "perception.pt")
    ckpt = torch.load(path, weights_only=True)
    ckpt["planner"] = {name: t for name, t in ckpt["planner"].items()
                       if not name.startswith("map_head.")}  # written before the map head
    torch.save(ckpt, path)
    out = tmp_path / "eval"
    assert main(["eval", "--cache", str(mini_cache_dir), "--split", "scene-0061",
                 "--checkpoint", str(path), "--out", str(out), "--no-progress"]) == 0
    said = capsys.readouterr().out
    assert "map not scored: the checkpoint has no map head" in said
    assert json.loads((out / "detection.json").read_text())["map"].startswith("not scored")
    assert not (out / "map.json").exists()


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

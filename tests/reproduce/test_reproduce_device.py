"""``stabledrive reproduce --device``: every stage (training, the sequential runs, the cost) of the
oracle and the camera reproduce run gets the device the user chose.

The stages' workers are replaced by recorders that stop the stage, so no model trains; the
device asked for is CUDA, which the recorders never touch (the test runs on a CPU machine)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import pytest
import torch

from stabledrive.cli import main
from stabledrive.config import get_preset, with_overrides
from stabledrive.data.cache import PlanningCache
from stabledrive.reproduce import Reproduction
from stabledrive.reproduce.plan import COST_VARIANTS, Fold
from stabledrive.training.distributed import DistributedContext

CUDA = torch.device("cuda", 0)
ON_CUDA = DistributedContext(device=CUDA)


class _Stop(Exception):
    """Raised by a recorder: the stage got as far as its worker."""


def _devices_seen(monkeypatch: pytest.MonkeyPatch, rep: Reproduction, cache: PlanningCache,
                  fold: Fold, workers: dict[str, str]) -> dict[str, Any]:
    """Run each stage of ``rep`` up to its worker; the device each worker was given, by stage.

    ``workers``: stage -> the dotted name of the function that does its work."""
    seen: dict[str, Any] = {}
    for key, target in workers.items():
        def record(*args: Any, key: str = key, **kwargs: Any) -> Any:
            if key == "train":  # every training stage, the perception one too
                seen[f"train {args[1]}"] = kwargs["context"].device
            else:
                seen[key] = kwargs["device"]
            raise _Stop(key)
        monkeypatch.setattr(target, record)
    variants = {name: (Path("unused.pt"), False) for name in COST_VARIANTS}
    stages = [lambda: rep.train_stage(cache, fold, "base", "base", 1, None),
              lambda: rep.infer(cache, fold, "t0", cache.split_indices(fold.eval),
                                Path("unused.pt"), False),
              lambda: rep.inference_cost(cache, fold, variants)]
    if rep.camera:
        stages.append(lambda: rep.train_perception(cache, fold))
    for stage in stages:
        with pytest.raises(_Stop):
            stage()
    return seen


def test_oracle_reproduce_passes_its_device_to_every_stage(
        mini_cache: PlanningCache, dataroot: Path, tmp_path: Path,
        monkeypatch: pytest.MonkeyPatch) -> None:
    rep = Reproduction(get_preset("mini-cpu"), tmp_path, dataroot, "v1.0-mini",
                       progress=False, log=lambda _: None, context=ON_CUDA)
    seen = _devices_seen(monkeypatch, rep, mini_cache, Fold("main", "mini_train", "mini_val"), {
        "train": "stabledrive.training.run.train",
        "run": "stabledrive.reproduce.run.run_checkpoint",
        "cost": "stabledrive.reproduce.run.checkpoint_cost_isolated"})
    assert seen == {"train base": CUDA, "run": "cuda:0", "cost": "cuda:0"}


def test_camera_reproduce_passes_its_device_to_every_stage(
        mini_cache: PlanningCache, dataroot: Path, tmp_path: Path,
        monkeypatch: pytest.MonkeyPatch) -> None:
    cfg = with_overrides(get_preset("camera-smoke"), ["model.perception=camera"])
    rep = Reproduction(cfg, tmp_path, dataroot, "v1.0-mini", progress=False,
                       log=lambda _: None, context=ON_CUDA)
    assert rep.camera and rep.history_frames == (1,)
    scenes = ("scene-0916",)
    seen = _devices_seen(monkeypatch, rep, mini_cache, Fold("main", scenes, scenes), {
        "train": "stabledrive.training.run.train",
        "run": "stabledrive.reproduce.run.run_checkpoint",
        "cost": "stabledrive.reproduce.run.checkpoint_cost"})
    assert seen == {"train perception": CUDA, "train base": CUDA, "run": "cuda:0",
                    "cost": "cuda:0"}


@pytest.mark.skipif(torch.cuda.is_available(), reason="needs a machine without CUDA")
def test_reproduce_refuses_cuda_without_cuda_in_one_line(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["reproduce", "--out", str(tmp_path / "run"), "--device", "cuda"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "CUDA is not available" in err, err
    assert not (tmp_path / "run").exists()  # refused before anything is written


def test_reproduce_refuses_a_one_stage_preset_in_one_line(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["reproduce", "--preset", "camera-learn", "--out", str(tmp_path / "run")]) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "train --stage perception --preset camera-learn" in err, err
    assert not (tmp_path / "run").exists()

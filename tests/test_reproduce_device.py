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
from stabledrive.reproduce.camera import CameraReproduction
from stabledrive.reproduce.plan import COST_VARIANTS, Fold

CUDA = torch.device("cuda", 0)


class _Stop(Exception):
    """Raised by a recorder: the stage got as far as its worker."""


def _recorder(seen: dict[str, Any], key: str, pick: Any) -> Any:
    def record(*args: Any, **kwargs: Any) -> Any:
        seen[key] = pick(args, kwargs)
        raise _Stop(key)
    return record


def _stages(rep: Reproduction, cache: PlanningCache, fold: Fold) -> None:
    """Run each stage up to its worker."""
    variants = {name: (Path("unused.pt"), False) for name in COST_VARIANTS}
    work = [lambda: rep.train_stage(cache, fold, "base", "base", 1, None),
            lambda: rep.infer(cache, fold, "t0", cache.split_indices(fold.eval),
                              Path("unused.pt"), False),
            lambda: rep.inference_cost(cache, fold, variants)]
    if isinstance(rep, CameraReproduction):
        work.append(lambda: rep.train_perception(cache, fold))
    for stage in work:
        with pytest.raises(_Stop):
            stage()


def test_oracle_reproduce_passes_its_device_to_every_stage(
        mini_cache: PlanningCache, dataroot: Path, tmp_path: Path,
        monkeypatch: pytest.MonkeyPatch) -> None:
    seen: dict[str, Any] = {}
    monkeypatch.setattr("stabledrive.training.loop.train", _recorder(
        seen, "train", lambda a, k: k["context"].device))
    monkeypatch.setattr("stabledrive.reproduce.run.run_checkpoint", _recorder(
        seen, "run", lambda a, k: k["device"]))
    monkeypatch.setattr("stabledrive.reproduce.run.checkpoint_cost_isolated", _recorder(
        seen, "cost", lambda a, k: k["device"]))
    rep = Reproduction(get_preset("mini-cpu"), tmp_path, dataroot, "v1.0-mini",
                       progress=False, log=lambda _: None, device=CUDA)
    _stages(rep, mini_cache, Fold("main", "mini_train", "mini_val"))
    assert seen == {"train": CUDA, "run": "cuda:0", "cost": "cuda:0"}


def test_camera_reproduce_passes_its_device_to_every_stage(
        mini_cache: PlanningCache, dataroot: Path, tmp_path: Path,
        monkeypatch: pytest.MonkeyPatch) -> None:
    seen: dict[str, Any] = {}
    monkeypatch.setattr("stabledrive.training.perception.loop.train_perception", _recorder(
        seen, "perception", lambda a, k: k["device"]))
    monkeypatch.setattr("stabledrive.training.loop.train", _recorder(
        seen, "train", lambda a, k: k["context"].device))
    monkeypatch.setattr("stabledrive.evaluation.inference.run_camera_checkpoint", _recorder(
        seen, "run", lambda a, k: k["device"]))
    monkeypatch.setattr("stabledrive.reproduce.camera.camera_checkpoint_cost", _recorder(
        seen, "cost", lambda a, k: k["device"]))
    cfg = with_overrides(get_preset("camera-smoke"), ["model.perception=camera"])
    rep = CameraReproduction(cfg, tmp_path, dataroot, "v1.0-mini", progress=False,
                             log=lambda _: None, device=CUDA)
    scenes = ("scene-0916",)
    _stages(rep, mini_cache, Fold("main", scenes, scenes))
    assert seen == {"perception": CUDA, "train": CUDA, "run": "cuda:0", "cost": "cuda:0"}


@pytest.mark.skipif(torch.cuda.is_available(), reason="needs a machine without CUDA")
def test_reproduce_refuses_cuda_without_cuda_in_one_line(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["reproduce", "--out", str(tmp_path / "run"), "--device", "cuda"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "CUDA is not available" in err, err
    assert not (tmp_path / "run").exists()  # refused before anything is written

"""What a new user meets first: a negative batch size, overrides data build ignores, a JPEG
missing from the dataroot, the order of the detection figure's camera panels."""

from __future__ import annotations

import contextlib
import io
import json
import os
import shutil
from pathlib import Path

import numpy as np
import pytest

from stabledrive.cli import main
from stabledrive.config import TrainConfig, get_preset, with_overrides
from stabledrive.data.cameras import CAMERA_CHANNELS


def _cli(*args: str) -> tuple[int, str, str]:
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        code = main(list(args))
    return code, out.getvalue(), err.getvalue()


def test_a_negative_batch_size_is_named_as_negative():
    with pytest.raises(ValueError, match=r"TrainConfig.batch_size must be >= 0 .*got -3"):
        with_overrides(get_preset("mini-cpu"), ["train.batch_size=-3"])
    with pytest.raises(ValueError, match=r"TrainConfig.global_batch_size must be >= 0"):
        TrainConfig(batch_size=0, global_batch_size=-24)


def test_data_build_refuses_overrides_it_would_ignore(tmp_path):
    code, _, err = _cli("data", "build", "--out", str(tmp_path / "cache"), "--set",
                        "train.steps=3")
    assert code == 2 and "train.steps=3" in err and "data build takes only data." in err
    assert len(err.strip().splitlines()) == 1 and not (tmp_path / "cache").exists()


def _dataroot_without(dataroot: Path, target: Path, missing: str) -> Path:
    """A copy of the bundled dataroot (tables copied, images linked) without one image."""
    (target / "v1.0-mini").mkdir(parents=True)
    for table in (dataroot / "v1.0-mini").glob("*.json"):
        shutil.copyfile(table, target / "v1.0-mini" / table.name)
    os.symlink(dataroot / "maps", target / "maps")
    for channel in CAMERA_CHANNELS:
        (target / "samples" / channel).mkdir(parents=True)
        for image in (dataroot / "samples" / channel).iterdir():
            if f"samples/{channel}/{image.name}" != missing:
                os.symlink(image, target / "samples" / channel / image.name)
    return target


def test_data_info_names_a_missing_jpeg(mini_cache, mini_cache_dir, dataroot, tmp_path):
    first = str(mini_cache.arrays["camera_image_path"][mini_cache.arrays["camera_present"]][0])
    root = _dataroot_without(dataroot, tmp_path / "root", first)
    cache = tmp_path / "cache"
    shutil.copytree(mini_cache_dir, cache)
    manifest = json.loads((cache / "manifest.json").read_text())
    manifest["dataroot"] = str(root)
    (cache / "manifest.json").write_text(json.dumps(manifest))
    code, out, err = _cli("data", "info", "--cache", str(cache))
    assert code == 0, err
    assert f"MISSING: 1 of {int(mini_cache.arrays['camera_present'].sum())} camera images" in out
    assert first in out
    code, out, _ = _cli("data", "info", "--cache", str(mini_cache_dir), "--json")
    assert json.loads(out)["missing_camera_images"]["count"] == 0  # the bundled data is whole


@pytest.mark.slow
def test_data_build_warns_about_a_missing_jpeg(mini_cache, dataroot, tmp_path):
    first = str(mini_cache.arrays["camera_image_path"][mini_cache.arrays["camera_present"]][0])
    root = _dataroot_without(dataroot, tmp_path / "root", first)
    code, _, err = _cli("data", "build", "--dataroot", str(root), "--out",
                        str(tmp_path / "cache"), "--no-progress")
    assert code == 0, err
    warning = [line for line in err.splitlines() if "WARNING" in line]
    assert len(warning) == 1 and "1 of" in warning[0] and first in warning[0], err


def test_camera_panels_run_left_to_right(mini_cache):
    pytest.importorskip("torchvision")
    from stabledrive.data.camera_dataset import detection_targets
    from stabledrive.plots.detections import BoxSet, sample_detections_figure

    index = int(np.flatnonzero(mini_cache.arrays["camera_present"].all(axis=1))[0])
    targets = detection_targets(mini_cache, [index])
    keep = targets.mask[0].numpy()
    gt = BoxSet(targets.center[0].double().numpy()[keep], targets.size[0].double().numpy()[keep],
                targets.yaw[0].double().numpy()[keep], np.ones(int(keep.sum())))
    figure = sample_detections_figure(mini_cache, index, gt, gt)
    panels = sorted(figure.axes[1:], key=lambda ax: (-round(ax.get_position().y0, 3),
                                                     ax.get_position().x0))
    assert [ax.get_title() for ax in panels] == [
        "CAM_FRONT_LEFT", "CAM_FRONT", "CAM_FRONT_RIGHT", "CAM_BACK_LEFT", "CAM_BACK",
        "CAM_BACK_RIGHT"]


def test_reproduce_saves_the_config_and_prints_one_line(tmp_path, monkeypatch):
    """The resolved config goes to RUN_DIR/config.json, stdout gets one line naming it (not the
    whole config); the run is stopped once the config is written."""
    from stabledrive.reproduce import Reproduction

    class Stop(Exception):
        pass

    def stop(self: Reproduction) -> None:
        raise Stop

    monkeypatch.setattr(Reproduction, "open_cache", stop)
    out = io.StringIO()
    with contextlib.redirect_stdout(out), pytest.raises(Stop):
        main(["reproduce", "--out", str(tmp_path / "run"), "--device", "cpu",
              "--set", "train.seed=7", "--no-progress"])
    lines = out.getvalue().strip().splitlines()
    assert lines == [f"reproduce: preset mini-cpu + train.seed=7; resolved config -> "
                     f"{tmp_path / 'run' / 'config.json'}; device cpu"]
    saved = json.loads((tmp_path / "run" / "config.json").read_text())
    assert saved["train"]["seed"] == 7

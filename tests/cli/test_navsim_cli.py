"""``stabledrive navsim build-log`` (the NAVSIM-format mini log) and ``navsim train`` from the
command line."""

from __future__ import annotations

import sys

from stabledrive.cli import main
from stabledrive.navsim.mini_log import read_log


def test_build_log_writes_the_layout_and_can_run_again(dataroot, tmp_path, capsys):
    args = ["navsim", "build-log", "--dataroot", str(dataroot), "--out", str(tmp_path)]
    assert main(args) == 0
    out = capsys.readouterr().out
    log = next((tmp_path / "navsim_logs" / "mini").glob("*.pkl"))
    assert f"41 frames -> {log}" in out and str(tmp_path / "sensor_blobs" / "mini") in out
    first = log.read_bytes()
    assert main(args) == 0  # the links to the same images are kept; the same log is written
    assert log.read_bytes() == first and len(read_log(log)) == 41


def test_build_log_of_a_scene_without_images_is_one_line(dataroot, tmp_path, capsys):
    status = main(["navsim", "build-log", "--dataroot", str(dataroot), "--out", str(tmp_path),
                   "--scene", "scene-0103"])
    err = capsys.readouterr().err
    assert status == 2 and len(err.strip().splitlines()) == 1
    assert "stabledrive navsim: error:" in err and "no CAM_FRONT keyframe" in err


def test_train_hands_its_options_and_hydras_overrides_to_the_stream_trainer(monkeypatch, capsys):
    """``stabledrive navsim train`` is ``python -m stabledrive.navsim.train`` (NAVSIM's code
    runs there; the whole run: tests/navsim/test_protocol.py); without NAVSIM's training
    config it is a one-line error."""
    from stabledrive.navsim import train

    given: list = []
    monkeypatch.setattr(train, "main", given.append)
    overrides = ["agent=stabledrive_camera_agent", "seed=0", "+trainer.params.max_steps=2"]
    assert main(["navsim", "train", "--segment-length", "7", *overrides]) == 0
    assert main(["navsim", "train", *overrides]) == 0
    assert given == [["--segment-length", "7", *overrides], overrides]
    monkeypatch.undo()
    monkeypatch.setitem(sys.modules, "navsim", None)  # NAVSIM not installed
    status = main(["navsim", "train", "seed=0"])
    err = capsys.readouterr().err
    assert status == 2 and len(err.strip().splitlines()) == 1, err
    assert "runs in NAVSIM's environment" in err and "import failed" in err

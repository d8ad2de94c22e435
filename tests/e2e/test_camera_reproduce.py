"""``stabledrive reproduce --preset camera-smoke`` at a tiny budget on the bundled real images:
perception -> base -> SMM-init -> T0 / T1 -> retire -> midpoint, MomAD† and no-memory baselines,
the oracle run's tables and figures plus detection / map metrics and the per-part cost."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest

from stabledrive.checkpoint import load_checkpoint
from stabledrive.cli import main

pytestmark = pytest.mark.slow

#: camera-smoke shrunk to one step per stage and a model that runs a cycle in ~0.1 s (96 x 32
#: images: nothing checked below depends on the input size; docs/decisions.md).
TINY = ["perception.d_model=32", "perception.detector.num_anchors=48",
        "perception.detector.num_temporal_instances=16", "perception.images.image_width=96",
        "perception.images.image_height=32", "perception.map.num_instances=16",
        "perception.map.num_temporal_instances=4", "model.d_model=32", "scaffold.d_model=32",
        "model.num_heads=2", "model.num_blocks=1", "model.max_agents=8", "model.max_polylines=4",
        "model.mamba.d_state=8", "optim.warmup_steps=1", "reproduce.perception_steps=1",
        "reproduce.base_steps=1", "reproduce.smm_init_steps=1", "reproduce.branch_steps=1",
        "reproduce.alphas=[0.5]", "reproduce.cost_repeats=1",
        "reproduce.bootstrap_resamples=20"]


def test_reproduce_camera_smoke_tiny(mini_cache_dir: Path, tmp_path: Path,
                                     capsys: pytest.CaptureFixture[str]) -> None:
    run = tmp_path / "run"
    shutil.copytree(mini_cache_dir, run / "cache")  # the same build; its stage is skipped
    argv = ["reproduce", "--preset", "camera-smoke", "--out", str(run), "--no-progress"]
    for item in TINY:
        argv += ["--set", item]
    assert main(argv) == 0, capsys.readouterr().err
    capsys.readouterr()
    config = json.loads((run / "config.json").read_text())
    assert config["model"]["perception"] == "camera"
    # The stages, chained: the camera base starts from the perception checkpoint.
    train = run / "main" / "train"
    stages = {name: load_checkpoint(train / name / "checkpoint.pt")["stage"] for name in
              ("perception", "base", "smm_init", "t0_smm", "t1_msts", "no_memory", "momad")}
    assert stages == {"perception": "perception", "base": "base", "smm_init": "smm-init",
                      "t0_smm": "smm", "t1_msts": "msts", "no_memory": "base",
                      "momad": "momentum"}
    starts = {"base": "perception", "smm_init": "base", "t0_smm": "smm_init",
              "t1_msts": "smm_init", "no_memory": "base", "momad": "base"}
    for name, parent in starts.items():
        extra = load_checkpoint(train / name / "checkpoint.pt")["extra"]
        assert extra["init"]["path"] == str((train / parent / "checkpoint.pt").resolve()), name
    base = load_checkpoint(train / "base" / "checkpoint.pt")
    assert any(k.startswith("backbone.") for k in base["planner"])
    # Train = eval frames, said first.
    summary = (run / "summary.md").read_text()
    assert "A smoke test, not a result" in summary.split("## Camera planner")[0]
    assert "scene-0916" in summary
    assert "identical parameters, FLOPs and state-dict keys: True" in summary
    tables = run / "tables"
    for name in ("main_comparison", "component_ablation", "panel_a_train_retire_midpoint",
                 "lt_subset", "alpha_sweep", "cost", "cost_parts", "perception"):
        assert (tables / f"{name}.md").is_file(), name
    main_table = json.loads((tables / "main_comparison.json").read_text())
    assert {row["num_samples"] for key, row in main_table.items()
            if key != "paired_differences"} == {29}
    perception = json.loads((tables / "perception.json").read_text())
    assert set(perception) == {"no_memory", "momad", "t0", "t1_on", "t1_off", "stabledrive"}
    assert all(p["num_samples"] == 41 for p in perception.values())
    parts = json.loads((tables / "cost_camera.json").read_text())
    assert [c["cycle"]["name"] for c in parts][0] == "SMM planner (T0, SMM-only)"
    assert "memory (smm)" in (tables / "cost_parts.md").read_text()
    for figure in ("comparison/comparison.png", "cross_cycle_drift.png",
                   "training_dynamics.png"):
        assert (run / "figures" / figure).is_file(), figure
    # Each variant's detection report is the devkit's, beside its perception block.
    t0 = run / "main" / "perception" / "t0"
    detection = json.loads((t0 / "detection.json").read_text())
    assert detection["mean_ap"] == perception["t0"]["detection"]["mean_ap"]
    assert (t0 / "map.md").is_file() and (t0 / "detection_results.json").is_file()

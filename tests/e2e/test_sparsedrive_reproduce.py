"""``stabledrive reproduce --preset sparsedrive-smoke`` at a tiny budget on the bundled images:
SparseDrive-S with the planning memory from random weights (anchors fitted on the fold) -> base
-> SMM-init -> T0 / T1 -> retire -> midpoint, MomAD† and no-memory baselines, every table and
figure plus the detection / map metrics and SMM's part of the cost."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest

from stabledrive.checkpoint import load_checkpoint
from stabledrive.cli import main

pytestmark = pytest.mark.slow

#: sparsedrive-smoke shrunk to one step per stage and two decoder layers of 24 box / 8
#: polyline instances (nothing checked below depends on the sizes).
TINY = ["sparsedrive.num_decoder=2", "sparsedrive.det.num_anchor=24",
        "sparsedrive.det.num_temp_instances=8", "sparsedrive.det.num_output=16",
        "sparsedrive.map.num_anchor=8", "sparsedrive.map.num_temp_instances=2",
        "sparsedrive.motion.num_detections=8", "sparsedrive.motion.num_map_instances=4",
        "sparsedrive.motion.motion_decoder_num_output=8",
        "model.max_agents=8", "model.max_polylines=4", "model.mamba.d_state=8",
        "optim.warmup_steps=1", "reproduce.base_steps=1", "reproduce.smm_init_steps=1",
        "reproduce.branch_steps=1", "reproduce.alphas=[0.5]", "reproduce.cost_repeats=1",
        "reproduce.bootstrap_resamples=20"]


def test_reproduce_sparsedrive_smoke_tiny(mini_cache_dir: Path, tmp_path: Path,
                                          capsys: pytest.CaptureFixture[str]) -> None:
    run = tmp_path / "run"
    shutil.copytree(mini_cache_dir, run / "cache")  # the same build; its stage is skipped
    argv = ["reproduce", "--preset", "sparsedrive-smoke", "--out", str(run), "--no-progress"]
    for item in TINY:
        argv += ["--set", item]
    assert main(argv) == 0, capsys.readouterr().err
    capsys.readouterr()
    config = json.loads((run / "config.json").read_text())
    assert config["perception"]["architecture"] == "sparsedrive"
    train = run / "main" / "train"
    stages = {name: load_checkpoint(train / name / "checkpoint.pt") for name in
              ("base", "smm_init", "t0_smm", "t1_msts", "no_memory", "momad")}
    assert {name: c["stage"] for name, c in stages.items()} == {
        "base": "base", "smm_init": "smm-init", "t0_smm": "smm", "t1_msts": "msts",
        "no_memory": "base", "momad": "momentum"}
    # A fresh SparseDrive base: upstream's tensor names, anchors fitted on the fold.
    base = stages["base"]
    assert "head.motion_plan_head.plan_anchor" in base["planner"]
    assert set(base["extra"]["init"]["anchors"]) == {"detection", "map", "motion", "plan"}
    assert stages["t1_msts"]["scaffold"] and any(
        k.startswith("memory.") for k in stages["t0_smm"]["planner"])
    summary = (run / "summary.md").read_text()
    assert "A smoke test, not a result" in summary
    assert "SparseDrive-S base from random weights, anchors fitted" in summary
    tables = run / "tables"
    for name in ("main_comparison", "component_ablation", "panel_a_train_retire_midpoint",
                 "lt_subset", "alpha_sweep", "cost", "cost_parts", "perception"):
        assert (tables / f"{name}.md").is_file(), name
    perception = json.loads((tables / "perception.json").read_text())
    assert set(perception) == {"no_memory", "momad", "t0", "t1_on", "t1_off", "stabledrive"}
    assert all(p["num_samples"] == 41 for p in perception.values())
    assert "upstream classes" in json.dumps(perception["t0"]["map"])
    parts = (tables / "cost_parts.md").read_text()
    assert "motion-planning head" in parts and "memory (smm)" in parts
    for figure in ("comparison/comparison.png", "cross_cycle_drift.png",
                   "training_dynamics.png"):
        assert (run / "figures" / figure).is_file(), figure

"""``stabledrive reproduce`` end to end on the bundled data at a tiny budget.

The run starts from a stand-in inference-cost table (`helpers.reproduce_runs`: the six cost
subprocesses, ~30 s, are skipped and the table's reuse is checked);
tests/e2e/test_tiny_reproduce_pinned.py measures the real one and checks it.
"""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from helpers.reproduce_runs import write_stand_in_costs

#: One scene-interaction block over 8 agents and 4 polylines, an 8-state SMM: nothing checked
#: below depends on the model's size.
TINY = ["--set", "reproduce.base_steps=3", "--set", "reproduce.branch_steps=2",
        "--set", "reproduce.smm_init_steps=1", "--set", "reproduce.cv_smm_init_steps=1",
        "--set", "reproduce.cv_base_steps=2", "--set", "reproduce.cv_branch_steps=1",
        "--set", "reproduce.bootstrap_resamples=50", "--set", "reproduce.alphas=[0.0,1.0]",
        "--set", "train.batch_size=2",
        "--set", "model.d_model=32", "--set", "scaffold.d_model=32",
        "--set", "model.num_heads=2", "--set", "model.num_blocks=1",
        "--set", "model.max_agents=8", "--set", "model.max_polylines=4",
        "--set", "model.mamba.d_state=8", "--set", "optim.warmup_steps=1"]

TABLES = ("main_comparison", "component_ablation", "panel_a_train_retire_midpoint",
          "history_length", "lt_subset", "alpha_sweep", "cross_validation",
          "cross_validation_history")
FIGURES = ("comparison/comparison.png", "cross_cycle_drift.png", "smm_history_weights.png",
           "alpha_sweep.png", "training_dynamics.png")


def _reproduce(out: Path, dataroot: Path, *extra: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "stabledrive", "reproduce", "--out", str(out),
                           "--dataroot", str(dataroot), "--no-progress", *TINY, *extra],
                          capture_output=True, text=True)


@pytest.mark.slow
def test_reproduce_writes_every_table_and_figure_and_resumes(dataroot, tmp_path):
    out = tmp_path / "run"
    stand_in = write_stand_in_costs(out).read_bytes()
    run = _reproduce(out, dataroot, "--preset", "mini-cpu-full", "--set", "reproduce.cv_folds=2",
                     "--set", "reproduce.seeds=[1]")
    assert run.returncode == 0, run.stderr[-3000:]
    for table in TABLES:
        assert (out / "tables" / f"{table}.md").stat().st_size > 0, table
        json.loads((out / "tables" / f"{table}.json").read_text())
    # An existing cost table is reused, not measured again.
    assert (out / "tables" / "cost.json").read_bytes() == stand_in
    assert not [key for key in json.loads((out / "timings.json").read_text())
                if key.startswith("cost/")]
    for figure in FIGURES:
        assert (out / "figures" / figure).stat().st_size > 0, figure
    # Each variant's evaluation: the three files of docs/reproduce.md (figures/comparison/ has
    # the curves).
    for folder in ("eval", "eval_lt"):
        assert {p.name for p in (out / "main" / folder / "stabledrive").iterdir()} == {
            "metrics.json", "metrics.md", "per_sample.csv"}, folder
    summary = (out / "summary.md").read_text()
    assert "identical parameters, FLOPs and state-dict keys: True" in summary
    assert "trained SMM initialisation theta_init (1 steps from the base)" in summary
    # The history study runs the full pipeline per n, in the main fold and in every CV fold.
    for fold in ("main", "cv0", "cv1"):
        for n in ("", "_2f", "_4f"):
            for stage in ("smm_init", "t0_smm", "t1_msts"):
                assert (out / fold / "train" / f"{stage}{n}" / "checkpoint.pt").is_file()
    # The sweep: both endpoints and the deployed midpoint (always added).
    sweep = json.loads((out / "tables" / "alpha_sweep.json").read_text())
    assert set(sweep) == {"alpha_0.00", "alpha_0.50", "alpha_1.00"}
    history = json.loads((out / "tables" / "history_length.json").read_text())
    assert {"StableDrive, 2-frame history (midpoint)", "StableDrive, 4-frame history (midpoint)",
            "T0 only, 4-frame history"} <= set(history)
    # Paired differences against MomAD† and T0 in every comparison table.
    for table in ("main_comparison", "lt_subset", "cross_validation", "history_length"):
        payload = json.loads((out / "tables" / f"{table}.json").read_text())
        pairs = {(d["variant"], d["reference"]) for d in payload["paired_differences"]}
        assert ("stabledrive", "t0") in pairs, table
        assert "Paired differences" in (out / "tables" / f"{table}.md").read_text()
    main = json.loads((out / "tables" / "main_comparison.json").read_text())
    row = next(d for d in main["paired_differences"]
               if (d["variant"], d["reference"]) == ("stabledrive", "momad"))
    table_difference = (main["StableDrive (midpoint)"]["reporting"]["paper_per_horizon"]["l2_m"]
                        ["avg"] - main["MomAD† (momentum, trained)"]["reporting"]
                        ["paper_per_horizon"]["l2_m"]["avg"])
    assert row["l2_m"]["estimate"] == pytest.approx(table_difference, abs=1e-9)
    assert row["l2_m"]["low"] <= row["l2_m"]["estimate"] <= row["l2_m"]["high"]
    # The seed study: the main comparison trained again with seed 1, its spread beside the
    # bootstrap; a difference counts only where both exclude 0.
    assert (out / "seed1" / "train" / "t1_msts" / "checkpoint.pt").is_file()
    assert not (out / "seed1" / "train" / "t1_msts_2f").exists()  # n = 1 only
    spread = json.loads((out / "tables" / "seed_spread.json").read_text())
    assert spread["seeds"] == [0, 1]
    assert spread["variants"]["stabledrive"]["l2_m"]["min"] <= spread["variants"][
        "stabledrive"]["l2_m"]["max"]
    for row in spread["differences"]:
        for metric in ("l2_m", "collision_rate", "tpc_momad_m"):
            block = row[metric]
            assert block["counts"] == (block["seeds_exclude_zero"]
                                       and block["bootstrap_excludes_zero"])
    assert "[seed_spread](tables/seed_spread.md)" in summary

    # A rerun redoes nothing: every stage's output is there.
    timings = json.loads((out / "timings.json").read_text())
    again = _reproduce(out, dataroot, "--preset", "mini-cpu-full", "--set",
                       "reproduce.cv_folds=2", "--set", "reproduce.seeds=[1]")
    assert again.returncode == 0, again.stderr[-3000:]
    assert "[reproduce] main/run/" not in again.stdout  # inference results are reused
    assert "[reproduce] main/train/base" in again.stdout  # training stages resume as no-ops
    rerun_timings = json.loads((out / "timings.json").read_text())
    for key, seconds in timings.items():
        if "/run/" in key:
            assert rerun_timings[key] == seconds, key

    # Same seed, fresh directory: the same tables. Every stage is redone except the two whose
    # outputs the compared tables do not depend on: the cache build (its key is still checked)
    # and the inference cost (the stand-in table, reused).
    fresh = tmp_path / "fresh"
    shutil.copytree(out / "cache", fresh / "cache")
    (fresh / "tables").mkdir()
    shutil.copy(out / "tables" / "cost.json", fresh / "tables" / "cost.json")
    third = _reproduce(fresh, dataroot, "--preset", "mini-cpu-full", "--set",
                       "reproduce.cv_folds=0", "--set", "reproduce.seeds=[]")
    assert third.returncode == 0, third.stderr[-3000:]
    for table in ("main_comparison", "panel_a_train_retire_midpoint", "lt_subset"):
        assert (json.loads((fresh / "tables" / f"{table}.json").read_text())
                == json.loads((out / "tables" / f"{table}.json").read_text())), table

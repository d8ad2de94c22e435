"""``stabledrive cost`` on camera checkpoints, on the bundled real images: the camera cycle per
part (backbone+neck, detection, map, planner, memory); the parts add up to the cycle; T0, T1-off
and the midpoint are identical in parameters, FLOPs and keys, T1-on costs more."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch
from helpers.camera_checkpoints import CONFIG, camera_planner, save_camera_checkpoint

from stabledrive.checkpoint import (Stage, load_checkpoint, merge_checkpoints, retire,
                                    save_checkpoint)
from stabledrive.cli import main
from stabledrive.training.scaffold import MotionStageScaffold

pytestmark = pytest.mark.slow

PARTS = ["backbone+neck", "detection", "map", "planner", "memory"]


def test_camera_cost_per_part_and_the_deployable_variants_are_identical(
        mini_cache_dir: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    torch.manual_seed(5)
    scaffold = MotionStageScaffold(CONFIG.scaffold, CONFIG.model.horizon_steps).state_dict()
    t0 = save_camera_checkpoint(tmp_path / "t0.pt", seed=0, stage=Stage.SMM)
    t1 = save_camera_checkpoint(tmp_path / "t1.pt", seed=1, stage=Stage.MSTS,
                                scaffold=dict(scaffold))
    t1_off = tmp_path / "t1_off.pt"
    save_checkpoint(t1_off, retire(load_checkpoint(t1)))
    midpoint = tmp_path / "midpoint.pt"
    merge_checkpoints(t0, t1_off, 0.5, midpoint)
    out = tmp_path / "cost.json"
    code = main(["cost", f"T0={t0}", f"T1-on={t1}:on", f"T1-off={t1_off}", f"SD={midpoint}",
                 "--cache", str(mini_cache_dir), "--split", "mini_val", "--warmup", "0",
                 "--repeats", "1", "--json", str(out)])
    printed = capsys.readouterr().out
    assert code == 0
    costs = {c["cycle"]["name"]: c for c in json.loads(out.read_text())}
    assert list(costs) == ["T0", "T1-on", "T1-off", "SD"]
    assert "memory (smm)" in printed and "**whole cycle** (192 x 64, cpu)" in printed

    def signature(c: dict) -> tuple:
        return (c["cycle"]["parameters"], c["cycle"]["flops"], c["cycle"]["num_state_dict_keys"],
                tuple((p["name"], p["parameters"], p["flops"]) for p in c["parts"]))

    assert signature(costs["T0"]) == signature(costs["T1-off"]) == signature(costs["SD"])
    assert costs["T1-on"]["cycle"]["flops"] > costs["T1-off"]["cycle"]["flops"]
    assert costs["T1-on"]["cycle"]["parameters"] == costs["T1-off"]["cycle"]["parameters"] + sum(
        v.numel() for v in scaffold.values())
    # Parameters of each part from the module tree, independently of the cost code.
    planner = camera_planner()
    owned = {"backbone+neck": "backbone.", "detection": "detector.", "map": "map_head.",
             "memory": "planner.memory."}
    for c in costs.values():
        parts = {p["name"]: p for p in c["parts"]}
        assert list(parts) == PARTS
        for part, prefix in owned.items():
            assert parts[part]["parameters"] == sum(
                p.numel() for n, p in planner.named_parameters() if n.startswith(prefix))
        # The four top-level parts are the whole cycle, in parameters and in counted FLOPs.
        top = PARTS[:4]
        assert sum(parts[p]["parameters"] for p in top) == c["cycle"]["parameters"]
        assert sum(parts[p]["flops"] for p in top) == c["cycle"]["flops"]
        assert 0 < parts["memory"]["flops"] < parts["planner"]["flops"]
        assert all(parts[p]["latency_ms"] > 0 for p in PARTS)
        share = c["memory_share"]
        assert share["flops"] == pytest.approx(parts["memory"]["flops"] / c["cycle"]["flops"])

"""``stabledrive train`` and ``stabledrive ckpt retire|merge|inspect`` from the command line."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from stabledrive.checkpoint import file_sha256, load_checkpoint
from stabledrive.cli import main
from stabledrive.config import MINI_CPU
from stabledrive.training.run import config_for_stage, train

TINY = ["model.d_model=32", "scaffold.d_model=32", "model.num_heads=2", "model.num_blocks=1",
        "model.max_agents=16", "model.mamba.d_state=8", "scaffold.mamba.d_state=8",
        "train.batch_size=4", "train.segments_per_scene=2", "optim.warmup_steps=2"]


def tiny_train(stage: str, steps: int, cache, out: Path, init: Path | None = None) -> Path:
    cfg = config_for_stage(MINI_CPU, stage, [*TINY, f"train.steps={steps}"])
    return train(cfg, stage, cache, out, init=init, show_progress=False).checkpoint


@pytest.fixture(scope="module")
def endpoints(mini_cache, tmp_path_factory) -> dict[str, Path]:
    root = tmp_path_factory.mktemp("endpoints")
    base = tiny_train("base", 2, mini_cache, root / "base")
    init = tiny_train("smm-init", 0, mini_cache, root / "init", base)
    return {"base": base, "t0": tiny_train("smm", 2, mini_cache, root / "t0", init),
            "t1": tiny_train("msts", 2, mini_cache, root / "t1", init)}


def test_train_command_writes_and_resumes(mini_cache_dir, tmp_path) -> None:
    out = tmp_path / "run"
    command = [sys.executable, "-m", "stabledrive", "train", "--stage", "base", "--cache",
               str(mini_cache_dir), "--steps", "2", "--out", str(out), "--no-progress"]
    for item in TINY:
        command += ["--set", item]
    first = subprocess.run(command, capture_output=True, text=True, timeout=120)
    assert first.returncode == 0, first.stderr[-3000:]
    assert "step 2; loss" in first.stdout
    # The resolved config goes to config.json and one line names it (not ~190 lines of JSON).
    assert f"resolved config -> {out / 'config.json'}" in first.stdout
    assert len(first.stdout.splitlines()) == 2, first.stdout
    config = json.loads((out / "config.json").read_text())
    assert config["model"]["d_model"] == 32 and config["train"]["steps"] == 2
    assert config["model"]["memory"] == "none"
    assert (out / "train_log.csv").read_text().count("\n") == 3

    before = file_sha256(out / "checkpoint.pt")
    other = subprocess.run(command + ["--set", "optim.lr=0.5"], capture_output=True, text=True,
                           timeout=120)
    assert other.returncode == 2
    assert "another config" in other.stderr and "optim.lr" in other.stderr
    assert file_sha256(out / "checkpoint.pt") == before


def test_retire_drops_exactly_the_scaffold(endpoints, tmp_path, capsys) -> None:
    out = tmp_path / "t1_off.pt"
    assert main(["ckpt", "retire", str(endpoints["t1"]), "--out", str(out)]) == 0
    assert "loads strict=True" in capsys.readouterr().out
    t0, t1, t1_off = (load_checkpoint(p) for p in (endpoints["t0"], endpoints["t1"], out))
    assert t1_off["stage"] == "retired" and not t1_off.get("scaffold")
    assert list(t1_off["planner"]) == list(t0["planner"])
    for name, tensor in t0["planner"].items():
        assert (t1_off["planner"][name].shape, t1_off["planner"][name].dtype) == \
            (tensor.shape, tensor.dtype)
        assert torch.equal(t1_off["planner"][name], t1["planner"][name])
    assert main(["ckpt", "retire", str(endpoints["t1"]), "--out", str(out)]) == 2
    assert "--force" in capsys.readouterr().err


@pytest.mark.parametrize("alpha", [0.0, 0.5, 1.0])
def test_merge_interpolates(endpoints, tmp_path, alpha, capsys) -> None:
    t1_off = tmp_path / "t1_off.pt"
    assert main(["ckpt", "retire", str(endpoints["t1"]), "--out", str(t1_off)]) == 0
    out, report = tmp_path / "merged.pt", tmp_path / "report.json"
    assert main(["ckpt", "merge", str(endpoints["t0"]), str(t1_off), "--alpha", str(alpha),
                 "--out", str(out), "--report", str(report)]) == 0
    printed = capsys.readouterr().out
    assert "‖C − A‖₂" in printed and "excluded" in printed
    a, b = load_checkpoint(endpoints["t0"])["planner"], load_checkpoint(t1_off)["planner"]
    merged = load_checkpoint(out)
    assert merged["stage"] == "merged" and not merged.get("optimizer")
    for name, tensor in merged["planner"].items():
        expected = {0.0: a[name], 1.0: b[name]}.get(
            alpha, ((a[name].double() + b[name].double()) / 2).to(a[name].dtype))
        assert torch.equal(tensor, expected), name
    record = json.loads(report.read_text())
    assert record["alpha"] == alpha and len(record["merged"]) == len(a)


def test_merge_refuses_unrelated_checkpoints(endpoints, tmp_path, capsys) -> None:
    out = tmp_path / "merged.pt"
    assert main(["ckpt", "merge", str(endpoints["base"]), str(endpoints["t0"]), "--out",
                 str(out)]) == 2
    assert "model.memory" in capsys.readouterr().err and not out.exists()

    planner = load_checkpoint(endpoints["t0"])["planner"]
    name = next(iter(k for k, v in planner.items() if v.dim() == 2))
    plain_a, plain_b = tmp_path / "a.pt", tmp_path / "b.pt"
    torch.save({**planner, "count": torch.tensor([1])}, plain_a)
    torch.save({**planner, name: planner[name].double(), "count": torch.tensor([2])}, plain_b)
    assert main(["ckpt", "merge", str(plain_a), str(plain_b), "--out", str(out)]) == 2
    assert name in capsys.readouterr().err and not out.exists()
    torch.save({**planner, "count": torch.tensor([2])}, plain_b)
    assert main(["ckpt", "merge", str(plain_a), str(plain_b), "--out", str(out)]) == 2
    assert "'count'" in capsys.readouterr().err and not out.exists()


def test_inspect_and_corrupt_input(endpoints, tmp_path, capsys) -> None:
    assert main(["ckpt", "inspect", str(endpoints["t1"]), "--json"]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["stage"] == "msts" and summary["scaffold_tensors"] > 0
    assert summary["has_optimizer"] and summary["has_rng"]
    corrupt = tmp_path / "corrupt.pt"
    corrupt.write_bytes(b"\x00garbage")
    assert main(["ckpt", "retire", str(corrupt), "--out", str(tmp_path / "x.pt")]) == 2
    assert "corrupt" in capsys.readouterr().err and not (tmp_path / "x.pt").exists()


def test_inference_cost_counts_flops_and_the_scaffold(endpoints, mini_cache, tmp_path) -> None:
    from stabledrive.checkpoint import retire, save_checkpoint
    from stabledrive.evaluation.cost import checkpoint_cost

    save_checkpoint(tmp_path / "t1_off.pt", retire(load_checkpoint(endpoints["t1"])))
    frames = mini_cache.split_indices("mini_val")
    costs = {name: checkpoint_cost(name, mini_cache, path, frames, scaffold_on=on, repeats=3,
                                   warmup=1).cycle
             for name, path, on in (("t0", endpoints["t0"], False),
                                    ("t1_on", endpoints["t1"], True),
                                    ("t1_off", tmp_path / "t1_off.pt", False),
                                    ("base", endpoints["base"], False))}
    for cost in costs.values():
        assert cost.flops > 0 and cost.parameters > 0 and cost.latency_ms > 0
    assert costs["t1_on"].flops > costs["t1_off"].flops
    assert costs["t1_on"].parameters > costs["t1_off"].parameters
    assert (costs["t0"].parameters, costs["t0"].flops, costs["t0"].num_state_dict_keys) == (
        costs["t1_off"].parameters, costs["t1_off"].flops, costs["t1_off"].num_state_dict_keys)
    assert costs["t0"].flops > costs["base"].flops  # SMM's memory path is counted

"""Two gloo processes under torchrun: training runs, ranks keep their own memory, one checkpoint."""

from __future__ import annotations

import csv
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from stabledrive.checkpoint import load_checkpoint
from stabledrive.config import MINI_CPU
from stabledrive.training.run import config_for_stage, train

TINY = ["model.d_model=32", "scaffold.d_model=32", "model.num_heads=2", "model.num_blocks=1",
        "model.max_agents=16", "model.mamba.d_state=8", "train.batch_size=3",
        "train.segments_per_scene=2", "optim.warmup_steps=2"]


LAUNCH = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node",
          "2"]


def _smm_args(mini_cache_dir: Path, base: Path) -> list[str]:
    """`stabledrive train` of the SMM stage from ``base``: 5 steps, checkpoints at 2 and 4."""
    args = ["train", "--stage", "smm", "--cache", str(mini_cache_dir), "--init",
            str(base / "checkpoint.pt"), "--steps", "5", "--device", "cpu", "--log-samples",
            "--no-progress", "--set", "train.checkpoint_every=2"]
    for item in TINY:
        args += ["--set", item]
    return args


def _torchrun(program: list[str], args: list[str], out: Path) -> subprocess.CompletedProcess:
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    return subprocess.run([*LAUNCH, *program, *args, "--out", str(out)], capture_output=True,
                          text=True, env=env, timeout=300, check=False)


@pytest.fixture(scope="module")
def straight(mini_cache, mini_cache_dir: Path, tmp_path_factory: pytest.TempPathFactory
             ) -> tuple[Path, list[str]]:
    """An uninterrupted 2-rank SMM run (its output folder and arguments), shared by the tests
    of this module: the gloo test checks it, the kill test resumes to it."""
    tmp = tmp_path_factory.mktemp("ddp")
    base = tmp / "base"
    train(config_for_stage(MINI_CPU, "base", [*TINY, "train.steps=1"]), "base", mini_cache, base,
          show_progress=False)
    args = _smm_args(mini_cache_dir, base)
    out = tmp / "straight"
    result = _torchrun(["-m", "stabledrive"], args, out)
    assert result.returncode == 0, result.stdout[-2000:] + result.stderr[-4000:]
    assert result.stdout.count("train smm: step 5") == 1  # rank 0 reports, rank 1 stays quiet
    return out, args


def test_two_rank_gloo_training(mini_cache, straight: tuple[Path, list[str]]) -> None:
    out = straight[0]
    assert sorted(p.name for p in out.iterdir() if p.suffix == ".pt") == ["checkpoint.pt"]
    assert not [p for p in out.iterdir() if p.name.endswith(".tmp")]
    checkpoint = load_checkpoint(out / "checkpoint.pt")
    assert checkpoint["step"] == 5 and checkpoint["extra"]["world_size"] == 2
    rank_states = checkpoint["scheduler"]["data"]
    assert len(rank_states) == 2 and len(checkpoint["rng"]["ranks"]) == 2
    memory = [state["memory"] for state in rank_states]
    assert memory[0]["valid"].any() and memory[1]["valid"].any()
    assert not torch.equal(memory[0]["queries"], memory[1]["queries"])

    with open(out / "train_samples.csv", newline="") as handle:
        rows = list(csv.DictReader(handle))
    assert len(rows) == 5 * 2 * 3
    tokens = {rank: {r["sample_token"] for r in rows if r["rank"] == rank} for rank in "01"}
    assert tokens["0"] and tokens["1"] and not tokens["0"] & tokens["1"]
    previous: dict[tuple[str, str], str] = {}
    for row in rows:
        # Rank-local memory: a row has history iff it continues its own previous sample.
        key = (row["rank"], row["row"])
        assert row["history_valid"] == ("0" if row["reset"] == "1" else "1"), row
        if row["reset"] == "0":
            index = mini_cache.indices_of_tokens([row["sample_token"], previous[key]])
            assert index[0] == index[1] + 1
        previous[key] = row["sample_token"]
    with open(out / "train_log.csv", newline="") as handle:
        assert [r["step"] for r in csv.DictReader(handle)] == ["1", "2", "3", "4", "5"]


KILL_AFTER_SAVE = """
import sys
import stabledrive.training.engine as engine
from stabledrive.cli import main

save = engine.save_run


def save_then_die(run, cfg, stage, step, path, context):
    save(run, cfg, stage, step, path, context)
    if step == {step}:
        raise SystemExit(3)  # a killed job: every rank stops right after this checkpoint


engine.save_run = save_then_die
sys.exit(main(sys.argv[1:]))
"""


def test_two_rank_run_killed_after_a_checkpoint_resumes_bit_for_bit(
        straight: tuple[Path, list[str]], tmp_path: Path) -> None:
    reference, args = straight
    script = tmp_path / "killed.py"
    script.write_text(KILL_AFTER_SAVE.replace("{step}", "4"))
    killed = _torchrun([str(script)], args, tmp_path / "resumed")
    assert killed.returncode != 0
    assert load_checkpoint(tmp_path / "resumed" / "checkpoint.pt")["step"] == 4
    resumed = _torchrun(["-m", "stabledrive"], args, tmp_path / "resumed")
    assert resumed.returncode == 0, resumed.stderr[-3000:]
    a = load_checkpoint(reference / "checkpoint.pt")
    b = load_checkpoint(tmp_path / "resumed" / "checkpoint.pt")
    assert a["step"] == b["step"] == 5
    for name, tensor in a["planner"].items():
        assert torch.equal(tensor, b["planner"][name]), name
    for rank in range(2):  # each rank's memory and sampler position carried across the kill
        for key, tensor in a["scheduler"]["data"][rank]["memory"].items():
            assert torch.equal(tensor, b["scheduler"]["data"][rank]["memory"][key]), key
    with open(tmp_path / "resumed" / "train_log.csv", newline="") as handle:
        assert [r["step"] for r in csv.DictReader(handle)] == ["1", "2", "3", "4", "5"]

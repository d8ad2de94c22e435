"""``reproduce`` on CUDA end to end at a tiny budget; skipped without a GPU (scripts/gpu_check.sh
runs it on a GPU machine).

* One process with ``--device cuda``: the files of the same run on CPU, finite losses and
  weights in every stage, and the base stage's first loss (the same initial weights
  on the same 8 rows, before any update) equal to the CPU's up to GPU rounding.
* With two or more GPUs, torchrun with one rank per GPU (nccl): rank 0 writes the one-process
  files once, and every stage trains to the one-process CUDA run's log to float tolerance. One
  GPU cannot hold two nccl ranks (nccl refuses two ranks on one device): skipped there.

Every run starts from a copy of the session's cache and a stand-in inference-cost table
(`helpers.reproduce_runs`), as in tests/reproduce/test_reproduce_torchrun.py, whose budgets
these are.
"""

from __future__ import annotations

import csv
import math
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from helpers.reproduce_runs import write_stand_in_costs
from stabledrive.checkpoint import load_checkpoint

pytestmark = [pytest.mark.slow,
              pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")]

# Global batch 8 (two ranks x 4 rows), one block over 8 agents and 4 polylines, 4-step branches.
SETTINGS = ["train.batch_size=0", "train.global_batch_size=8", "model.d_model=32",
            "scaffold.d_model=32", "model.num_heads=2", "model.num_blocks=1",
            "model.max_agents=8", "model.max_polylines=4", "model.mamba.d_state=8",
            "reproduce.base_steps=4", "reproduce.smm_init_steps=2", "reproduce.branch_steps=4",
            "reproduce.cv_folds=0", "reproduce.bootstrap_resamples=20", "reproduce.alphas=[0.5]"]
STAGES = ("base", "smm_init", "t0_smm", "t1_msts", "no_memory", "momad")


def _run(folder: Path, cache_dir: Path, dataroot: Path, device: str, ranks: int = 1) -> Path:
    """FOLDER/run after a tiny ``reproduce`` on DEVICE (under torchrun with RANKS > 1)."""
    out = folder / "run"
    shutil.copytree(cache_dir, out / "cache")
    write_stand_in_costs(out)
    launcher = [sys.executable]
    if ranks > 1:
        launcher += ["-m", "torch.distributed.run", "--standalone", "--nproc_per_node",
                     str(ranks)]
    command = [*launcher, "-m", "stabledrive", "reproduce", "--preset", "mini-cpu", "--out",
               str(out), "--dataroot", str(dataroot), "--device", device, "--no-progress"]
    for item in SETTINGS:
        command += ["--set", item]
    done = subprocess.run(command, capture_output=True, text=True, timeout=400, check=False,
                          env={**os.environ, "OMP_NUM_THREADS": "1"})
    assert done.returncode == 0, done.stdout[-2000:] + done.stderr[-4000:]
    assert done.stdout.count("reproduce: done") == 1
    if ranks > 1:
        assert (f"[reproduce] {ranks} ranks (nccl), global batch 8 = {8 // ranks} rows per rank"
                in done.stdout), done.stdout[-2000:]
    return out


def _files(out: Path) -> set[str]:
    return {str(p.relative_to(out)) for p in out.rglob("*") if p.is_file()}


def _log(out: Path, stage: str) -> list[dict[str, float]]:
    with open(out / "main" / "train" / stage / "train_log.csv", newline="") as handle:
        return [{k: float(v) for k, v in row.items()} for row in csv.DictReader(handle)]


@pytest.fixture(scope="module")
def cpu_run(mini_cache_dir: Path, dataroot: Path, tmp_path_factory: pytest.TempPathFactory
            ) -> Path:
    return _run(tmp_path_factory.mktemp("cpu"), mini_cache_dir, dataroot, "cpu")


@pytest.fixture(scope="module")
def cuda_run(mini_cache_dir: Path, dataroot: Path, tmp_path_factory: pytest.TempPathFactory
             ) -> Path:
    return _run(tmp_path_factory.mktemp("cuda"), mini_cache_dir, dataroot, "cuda")


def test_a_cuda_run_writes_the_cpu_runs_files_from_the_same_first_loss(
        cpu_run: Path, cuda_run: Path) -> None:
    assert _files(cuda_run) == _files(cpu_run)
    for stage in STAGES:
        rows = _log(cuda_run, stage)
        assert [r["step"] for r in rows] == [r["step"] for r in _log(cpu_run, stage)], stage
        assert all(math.isfinite(r["loss"]) for r in rows), stage
        checkpoint = load_checkpoint(cuda_run / "main" / "train" / stage / "checkpoint.pt")
        assert all(torch.isfinite(t).all() for t in checkpoint["planner"].values()
                   if t.is_floating_point()), stage
    # Step 1 of the base stage: seeded weights, the sampler's first 8 rows, no update yet.
    first_cuda, first_cpu = _log(cuda_run, "base")[0], _log(cpu_run, "base")[0]
    assert first_cuda["loss"] == pytest.approx(first_cpu["loss"], rel=1e-4)


def test_nccl_ranks_write_the_one_process_files_once_and_train_alike(
        cuda_run: Path, mini_cache_dir: Path, dataroot: Path, tmp_path: Path) -> None:
    if torch.cuda.device_count() < 2:
        pytest.skip("nccl needs one GPU per rank: this machine has one")
    ranks = 2  # the global batch of 8 divides over them
    nccl = _run(tmp_path, mini_cache_dir, dataroot, "cuda", ranks=ranks)
    assert _files(nccl) == _files(cuda_run)
    for stage in STAGES:
        one, many = _log(cuda_run, stage), _log(nccl, stage)
        assert [r["step"] for r in many] == [r["step"] for r in one], stage
        for a, b in zip(one, many):
            assert b["lr"] == a["lr"], stage
            # Float32 sums in another order (per rank, then over ranks) and GPU atomics: the
            # gloo test's 1e-5 on CPU, loosened tenfold.
            assert b["loss"] == pytest.approx(a["loss"], rel=1e-4), (stage, a["step"])
        checkpoint = load_checkpoint(nccl / "main" / "train" / stage / "checkpoint.pt")
        assert checkpoint["extra"]["world_size"] == ranks

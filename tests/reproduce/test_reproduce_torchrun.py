"""``reproduce`` under torchrun (2 gloo ranks) and under faults, end to end at tiny budgets.

* Two ranks write the one-process run's files, each by rank 0 (rank 1's writes are recorded by
  an audit wrapper and must be none), and train every stage to the one-process run's log to
  float tolerance: every loss is normalised by the global batch's counts (docs/reproduce.md).
* One rank SIGKILLed mid-stage (torchrun then tears the job down), then the whole job (every
  rank) SIGKILLed mid-stage, rerun with the same command, end with the uninterrupted run's
  tables byte for byte (fault-injection hook: `stabledrive.training.fault_injection`).

Every run starts from a copy of the session's cache (no data build) and a stand-in inference-cost
table (`helpers.reproduce_runs`: no cost subprocesses, ~30 s;
tests/e2e/test_tiny_reproduce_pinned.py measures the real one).
"""

from __future__ import annotations

import csv
import os
import shutil
import socket
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest
import torch

from helpers.reproduce_runs import write_stand_in_costs
from stabledrive.checkpoint import load_checkpoint
from stabledrive.config import get_preset, with_overrides
from stabledrive.data.sampler import SceneSequentialSampler, scene_segments
from stabledrive.models.anchors import training_anchors
from stabledrive.models.planner import Planner
from stabledrive.training.losses import base_loss
from stabledrive.training.run import config_for_stage
from stabledrive.reproduce.run import global_batch_config
from stabledrive.training.fault_injection import KILL_AFTER_STEP

# Both runs share the global batch 8 (one rank x 8 rows, two ranks x 4) and a small model (one
# block over 8 agents and 4 polylines); branches of 4 steps checkpointed every 2, so a kill
# after step 3 resumes mid-stage from step 2. The alpha sweep is the midpoint alone.
BATCH = ["train.batch_size=0", "train.global_batch_size=8"]
MODEL = ["model.d_model=32", "scaffold.d_model=32", "model.num_heads=2", "model.num_blocks=1",
         "model.max_agents=8", "model.max_polylines=4", "model.mamba.d_state=8"]
TINY = ["reproduce.base_steps=4", "reproduce.smm_init_steps=2", "reproduce.branch_steps=4",
        "reproduce.cv_folds=0", "reproduce.cost_repeats=1", "reproduce.bootstrap_resamples=20",
        "reproduce.alphas=[0.5]", *MODEL, *BATCH, "train.checkpoint_every=2"]
LOGGED = ("plan_cls", "plan_reg", "agent_reg", "agent_cls", "base", "phase", "far",
          "long", "long_y", "long_vy", "long_ay")
# The training stages of mini-cpu's main fold (the history study is mini-cpu-full's).
STAGES = ("base", "smm_init", "t0_smm", "t1_msts", "no_memory", "momad")

# Runs ``stabledrive`` recording every file or folder the process creates or changes under
# RUN_DIR (os.open for writing, builtin open for writing, os.replace, os.mkdir) into
# AUDIT_DIR/rank<RANK>.txt (created at the first such path): one path per line.
AUDIT = '''
import builtins, io, os, sys
run_dir, audit = os.path.realpath(sys.argv[1]), sys.argv[2]
real_open, real_os_open = builtins.open, os.open
real_replace, real_mkdir = os.replace, os.mkdir
log_path = os.path.join(audit, "rank" + os.environ.get("RANK", "0") + ".txt")

def note(path):
    path = os.path.realpath(os.fspath(path))
    if path.startswith(run_dir):
        with real_open(log_path, "a") as log:
            log.write(path + "\\n")

def audited_open(file, mode="r", *args, **kwargs):
    if isinstance(file, (str, bytes, os.PathLike)) and set(mode) & set("wax+"):
        note(file)
    return real_open(file, mode, *args, **kwargs)

def audited_os_open(path, flags, *args, **kwargs):
    if flags & (os.O_WRONLY | os.O_RDWR | os.O_CREAT):
        note(path)
    return real_os_open(path, flags, *args, **kwargs)

def audited_replace(source, target, *args, **kwargs):
    note(target)
    return real_replace(source, target, *args, **kwargs)

def audited_mkdir(path, *args, **kwargs):
    note(path)
    return real_mkdir(path, *args, **kwargs)

builtins.open = io.open = audited_open
os.open, os.replace, os.mkdir = audited_os_open, audited_replace, audited_mkdir
from stabledrive.cli import main
sys.exit(main(sys.argv[3:]))
'''


def _reproduce(out: Path, dataroot: Path, audit: Path, ranks: int = 1, kill: str | None = None
               ) -> subprocess.CompletedProcess:
    """``stabledrive reproduce`` at the TINY budgets, in one process or under torchrun."""
    launcher = [sys.executable]
    if ranks > 1:
        launcher += ["-m", "torch.distributed.run", "--standalone", "--nproc_per_node",
                     str(ranks)]
    return subprocess.run(_command(launcher, out, dataroot, audit), capture_output=True,
                          text=True, env=_environment(kill), timeout=600, check=False)


def _command(launcher: list[str], out: Path, dataroot: Path, audit: Path) -> list[str]:
    """The audited ``stabledrive reproduce`` at the TINY budgets, after ``launcher``."""
    script = audit / "audited_stabledrive.py"
    script.write_text(AUDIT)
    args = [str(out), str(audit), "reproduce", "--preset", "mini-cpu", "--out", str(out),
            "--dataroot", str(dataroot), "--device", "cpu", "--no-progress"]
    for item in TINY:
        args += ["--set", item]
    return [*launcher, str(script), *args]


def _environment(kill: str | None = None) -> dict[str, str]:
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    env.pop(KILL_AFTER_STEP, None)
    if kill:
        env[KILL_AFTER_STEP] = kill
    return env


def _seeded(folder: Path, cache_dir: Path) -> Path:
    """FOLDER/run holding a copy of the cache and a stand-in ``tables/cost.json`` (made-up
    costs, the same in every run), and an empty FOLDER/audit."""
    shutil.copytree(cache_dir, folder / "run" / "cache")
    write_stand_in_costs(folder / "run")
    (folder / "audit").mkdir()
    return folder


def _files(out: Path) -> set[str]:
    return {str(p.relative_to(out)) for p in out.rglob("*") if p.is_file()}


def _tables(out: Path) -> dict[str, bytes]:
    return {p.name: p.read_bytes() for p in sorted((out / "tables").iterdir())}


def _log(path: Path) -> list[dict[str, float]]:
    with open(path, newline="") as handle:
        return [{k: float(v) for k, v in row.items()} for row in csv.DictReader(handle)]


@pytest.fixture(scope="module")
def one_rank(mini_cache_dir: Path, dataroot: Path, tmp_path_factory: pytest.TempPathFactory
             ) -> Path:
    """An uninterrupted one-process run (its RUN_DIR)."""
    folder = _seeded(tmp_path_factory.mktemp("one_rank"), mini_cache_dir)
    out = folder / "run"
    result = _reproduce(out, dataroot, folder / "audit")
    assert result.returncode == 0, result.stdout[-2000:] + result.stderr[-4000:]
    return out


@pytest.fixture(scope="module")
def two_ranks(mini_cache_dir: Path, dataroot: Path,
              tmp_path_factory: pytest.TempPathFactory) -> Path:
    """An uninterrupted 2-rank gloo run (its RUN_DIR)."""
    folder = _seeded(tmp_path_factory.mktemp("two_ranks"), mini_cache_dir)
    out = folder / "run"
    result = _reproduce(out, dataroot, folder / "audit", ranks=2)
    assert result.returncode == 0, result.stdout[-2000:] + result.stderr[-4000:]
    assert result.stdout.count("reproduce: done") == 1  # rank 1 prints nothing
    assert "[reproduce] 2 ranks (gloo), global batch 8 = 4 rows per rank" in result.stdout
    return out


@pytest.mark.slow
def test_two_ranks_write_the_one_process_files_once_and_train_alike(
        one_rank: Path, two_ranks: Path) -> None:
    assert _files(two_ranks) == _files(one_rank)
    assert not [name for name in _files(two_ranks) if name.endswith(".tmp")]
    audit = two_ranks.parent / "audit"
    assert (audit / "rank0.txt").read_text()
    assert not (audit / "rank1.txt").exists()  # rank 1 created or changed nothing in RUN_DIR
    assert (two_ranks / "config.json").read_bytes() == (one_rank / "config.json").read_bytes()
    for run in (one_rank, two_ranks):
        trained = {log.parent.name for log in (run / "main" / "train").glob("*/train_log.csv")}
        assert trained == set(STAGES)
    for stage in STAGES:
        one = _log(one_rank / "main" / "train" / stage / "train_log.csv")
        two = _log(two_ranks / "main" / "train" / stage / "train_log.csv")
        assert [r["step"] for r in two] == [r["step"] for r in one], stage
        for a, b in zip(one, two):
            assert b["lr"] == a["lr"], stage
            # Only the order of the float32 sums differs (per rank, then over ranks): measured
            # <= 1e-7 relative on the loss, <= 2.4e-7 on a term (2026-12-24); with the preset's
            # model (d_model 64, 2 blocks, 32 agents) <= 2.8e-6 and <= 1.4e-5, long_ay
            # (accelerations, sums of large terms of either sign).
            assert b["loss"] == pytest.approx(a["loss"], rel=1e-5), (stage, a["step"])
            for name in LOGGED:
                if name in a:
                    assert b[name] == pytest.approx(a[name], rel=5e-5), (stage, a["step"], name)
        checkpoint = load_checkpoint(two_ranks / "main" / "train" / stage / "checkpoint.pt")
        assert checkpoint["extra"]["world_size"] == 2
        assert checkpoint["extra"]["batch_size_per_rank"] == 4


@pytest.mark.slow
def test_two_ranks_log_the_global_batch_loss_of_step_one(
        one_rank: Path, two_ranks: Path, mini_cache) -> None:
    """Step 1 of the base stage, recomputed by hand: the same weights on the same 8 rows; one
    process logs their loss, two ranks the mean of two 4-row losses. Each rank's terms are
    normalised by the global batch's counts over the world size, so that mean is the 8-row
    loss; normalised by each rank's own counts (agents, future steps) it would not be."""
    cfg = config_for_stage(with_overrides(get_preset("mini-cpu"), [*MODEL, *BATCH]), "base")
    one = _log(one_rank / "main" / "train" / "base" / "train_log.csv")[0]
    two = _log(two_ranks / "main" / "train" / "base" / "train_log.csv")[0]
    alone, = _step_one_losses(mini_cache, cfg, world_size=1)
    own = _step_one_losses(mini_cache, cfg, world_size=2)
    assert one["loss"] == pytest.approx(alone.total.item(), rel=1e-6)
    assert two["loss"] == pytest.approx(one["loss"], rel=1e-6)
    own_mean = (own[0].total.item() + own[1].total.item()) / 2
    assert abs(own_mean - one["loss"]) > 1e-3 * one["loss"]  # what the global counts remove


def _step_one_losses(cache: Any, cfg: Any, world_size: int) -> list[Any]:
    """Every rank's step-1 base-stage losses (`training.loop`'s start: seed, anchors, planner;
    each rank's first sampler batch)."""
    indices = cache.split_indices("mini_train")
    segments = scene_segments(cache.arrays["scene_name"][indices], indices,
                              cfg.train.segments_per_scene)
    torch.manual_seed(cfg.train.seed)
    anchors = training_anchors(cache, indices, cfg.model.num_modes, cfg.train.seed,
                               cfg.model.num_commands)
    planner = Planner(cfg.model, anchors)
    rows = cfg.train.rows_per_rank(world_size)
    losses = []
    for rank in range(world_size):
        sampler = SceneSequentialSampler(segments, rows, rank=rank, world_size=world_size,
                                         seed=cfg.train.seed)
        batch_rows, reset = next(sampler)
        batch, targets = cache.batch(batch_rows, cfg.model.max_agents, cfg.model.max_polylines,
                                     reset=reset)
        with torch.no_grad():
            output, _ = planner(batch, planner.initial_memory(rows), targets.command)
            losses.append(base_loss(output, targets, batch.agent_xy, batch.agent_mask,
                                    cfg.loss))
    return losses


@pytest.mark.slow
def test_a_killed_rank_and_a_killed_job_resume_to_the_same_tables(
        two_ranks: Path, mini_cache_dir: Path, dataroot: Path, tmp_path: Path) -> None:
    """Rank 1 dies after step 3 of T0 (torchrun stops rank 0), the rerun dies whole after step 3
    of T1 (every rank), the next rerun finishes: the uninterrupted run's tables, byte for
    byte."""
    folder = _seeded(tmp_path, mini_cache_dir)
    out = folder / "run"
    before = {}
    for kill, stage in (("main/train/t0_smm:3:1", "t0_smm"), ("main/train/t1_msts:3:*", "t1_msts")):
        killed = _reproduce(out, dataroot, folder / "audit", ranks=2, kill=kill)
        assert killed.returncode != 0, killed.stdout[-2000:]
        assert "Signal 9" in killed.stderr or "SIGKILL" in killed.stderr, killed.stderr[-3000:]
        # Checkpointed at step 2 (the cadence); the rerun resumes there, mid-stage.
        assert load_checkpoint(out / "main" / "train" / stage / "checkpoint.pt")["step"] == 2
        assert not (out / "tables" / "main_comparison.md").exists()
        before[stage] = _log_lines(out, stage)
        # Rank 0 logs step 3 unless torchrun stops it first (it does not wait for rank 1).
        assert [row.split(",")[0] for row in before[stage]][:2] == ["1", "2"], stage
    again = _reproduce(out, dataroot, folder / "audit", ranks=2)
    assert again.returncode == 0, again.stderr[-3000:]
    assert _tables(out) == _tables(two_ranks)
    for stage, rows in before.items():
        after = _log_lines(out, stage)
        assert [row.split(",")[0] for row in after] == ["1", "2", "3", "4"], stage
        # Rows 1-2 are the killed run's, timings included: resumed from step 2, not redone.
        assert after[:2] == rows[:2] and after[2:3] != rows[2:3], stage
    assert not (folder / "audit" / "rank1.txt").exists()


@pytest.mark.slow
def test_two_nodes_rendezvous_into_the_two_rank_run(
        two_ranks: Path, mini_cache_dir: Path, dataroot: Path, tmp_path: Path) -> None:
    """The multi-node command of docs/reproduce.md (``--nnodes 2 --rdzv-backend c10d
    --rdzv-endpoint HOST:PORT``), as two one-process nodes on this machine: every process is
    LOCAL_RANK 0 of its node, yet only global rank 0 writes, and the world of 2 ends with the
    2-rank run's tables and training logs, byte for byte."""
    folder = _seeded(tmp_path, mini_cache_dir)
    out = folder / "run"
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        port = probe.getsockname()[1]
    launcher = [sys.executable, "-m", "torch.distributed.run", "--nnodes", "2",
                "--nproc_per_node", "1", "--rdzv-backend", "c10d", "--rdzv-endpoint",
                f"127.0.0.1:{port}", "--rdzv-id", "two-nodes"]
    command = _command(launcher, out, dataroot, folder / "audit")
    nodes = [subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                              text=True, env=_environment()) for _ in range(2)]
    outputs = [node.communicate(timeout=600) for node in nodes]
    for node, (stdout, stderr) in zip(nodes, outputs):
        assert node.returncode == 0, stdout[-2000:] + stderr[-4000:]
    assert sum(stdout.count("reproduce: done") for stdout, _ in outputs) == 1
    assert (folder / "audit" / "rank0.txt").read_text()
    assert not (folder / "audit" / "rank1.txt").exists()
    assert _tables(out) == _tables(two_ranks)
    for stage in STAGES:
        assert (_log_lines(out, stage)[0].split(",")[1:3]
                == _log_lines(two_ranks, stage)[0].split(",")[1:3]), stage


def _log_lines(out: Path, stage: str) -> list[str]:
    """The step rows of a main-fold stage's train_log.csv, as text."""
    return (out / "main" / "train" / stage / "train_log.csv").read_text().splitlines()[1:]


def test_the_preset_batch_is_the_global_batch_on_several_ranks() -> None:
    cfg = get_preset("mini-cpu")  # train.batch_size=8: its batch in one process
    assert global_batch_config(cfg, 1) is cfg
    two = global_batch_config(cfg, 2)
    assert (two.train.batch_size, two.train.global_batch_size) == (0, 8)
    assert two.train.rows_per_rank(2) == 4
    with pytest.raises(ValueError, match="train.batch_size=8 is the global batch, which does "
                                         "not divide over 3 ranks"):
        global_batch_config(cfg, 3)
    full = with_overrides(cfg, ["train.batch_size=0", "train.global_batch_size=24"])
    assert global_batch_config(full, 4) is full
    with pytest.raises(ValueError, match="global_batch_size=24 does not divide over 5 ranks"):
        global_batch_config(full, 5)

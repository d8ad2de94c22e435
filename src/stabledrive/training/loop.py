"""The oracle planner's training stages (SPEC §4), with exact resume and torchrun DDP.

Stages (`stabledrive.checkpoint.Stage`) and what they train:

- ``base``: the planner without memory, from scratch; anchors by k-means on the training split.
- ``smm-init``: the SMM planner initialised from a base checkpoint (every base tensor loaded,
  the new memory tensors fresh, alpha_mem = ``model.memory_alpha_init``), then trained for
  ``train.steps`` steps -- 0 gives the pure initialisation theta_init.
- ``smm``: continue theta_init with SMM only (endpoint T0).
- ``msts``: continue theta_init with SMM plus the scaffold (endpoint T1): L_MSTS on the refined
  plan.
- ``momentum``: the MomAD-style momentum planner from the same base checkpoint.

Every step draws scene-sequential rows (`SceneSequentialSampler`), runs the planner with the
memory its rows returned on the previous step (detached; the planner resets rows on a new
segment or any discontinuity), computes the loss on the GT-command branch, and takes one AdamW
step (linear warm-up, cosine annealing, gradient clipping). Under torchrun each rank has its own
segments and memory; gradients are averaged over ranks (`distributed.average_gradients`).

Output directory (rank 0 writes it):

    DIR/config.json       the resolved config
    DIR/checkpoint.pt     the latest checkpoint (atomic), every ``train.checkpoint_every`` steps
                          and at the end; training resumes from it when present
    DIR/train_log.csv     one row per step: step, lr, loss, unweighted terms, grad_norm,
                          history_valid (fraction of rows with memory), samples_per_s
    DIR/train_samples.csv with ``log_samples``: step, rank, row, sample_token, reset,
                          history_valid of every row (which rank saw what, and its memory)
    DIR/tensorboard/      the same scalars every ``train.log_every`` steps, when TensorBoard
                          is installed (the progress bar's loss refreshes as often)

`training.run.train` checks the stage and config and calls `train_oracle` here (or
`camera_loop.train_camera` for the camera planner); the run state, optimiser step, log and
checkpoint are the engine's (`training.engine`).

Checkpoint payload (`run_state.save_run`): "planner" and "scaffold" state dicts of the unwrapped
modules, "optimizer", "scheduler" = {"lr": the LR schedule, "data": per rank {"sampler":
position of its SceneSequentialSampler, "memory": the MemoryState tensors carried into the
next step}}, "rng" = {"ranks": per rank `capture_rng_state()`}, and "extra" (world size,
initialisation record, losses). Resuming restores all of it, so on CPU steps after a resume
equal an uninterrupted run bit for bit. A resume needs the same config in the sections that
decide the weights (`RESUME_SECTIONS`; logging and checkpoint cadence may differ), the same
stage, split and number of ranks (`run_state.read_resume`).
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any, Iterator, Sequence

import numpy as np
import torch
from torch import nn

from stabledrive.checkpoint import Stage, file_sha256, load_checkpoint
from stabledrive.config import ModelConfig, OptimConfig, StableDriveConfig, to_dict
from stabledrive.data.cache import PlanningCache
from stabledrive.data.sampler import SceneSequentialSampler, scene_segments
from stabledrive.models.anchors import training_anchors
from stabledrive.models.loading import PERCEPTION_CHECKPOINT_NOTE
from stabledrive.models.planner import Planner
from stabledrive.progress import progress_bar
from stabledrive.training.distributed import DistributedContext, broadcast_parameters
from stabledrive.training.engine import (TrainResult, build_scheduler, finish_step,
                                         open_step_log, optimise, prepare_parameters)
from stabledrive.training.losses import base_loss, msts_loss
from stabledrive.training.run_state import (CHECKPOINT_NAME, PlannerRun, config_differences,
                                            restore_planner_run, save_run, split_record)
from stabledrive.training.scaffold import MotionStageScaffold
from stabledrive.training.step_log import LOG_NAME, Meter, StepLog

__all__ = ["BASE_TERMS", "MSTS_TERMS", "RESUME_SECTIONS", "build_optimizer",
           "load_initial_weights", "train_oracle"]

BASE_TERMS = ("base", "plan_cls", "plan_reg", "agent_reg", "agent_cls")
MSTS_TERMS = BASE_TERMS + ("phase", "far", "long", "long_y", "long_vy", "long_ay")
#: Config sections that decide a training run's result: a resume must match them exactly.
RESUME_SECTIONS = ("data", "model", "scaffold", "loss", "optim", "train")
# Model fields a stage may change relative to its initialisation checkpoint: the memory (a
# base planner has none, so its memory Mamba shape is free too).
_MEMORY_FIELDS = ("memory", "history_frames", "memory_alpha_init", "mamba.d_state",
                  "mamba.d_conv", "mamba.expand")



# ---------------------------------------------------------------------------------------------
# Optimiser and initialisation from another stage
# ---------------------------------------------------------------------------------------------


def build_optimizer(modules: Sequence[nn.Module], cfg: OptimConfig) -> torch.optim.AdamW:
    """AdamW; weight decay only on matrices (not on biases, norms, scales or SSM A_log / D).

    The multi-tensor implementation (``foreach``) on CPU too, where torch would loop over the
    tensors one by one: the same operations, so the same numbers bit for bit (a seeded run's log
    and checkpoint are unchanged), at 2-3 ms less per mini-cpu step (docs/results.md "MSTS step
    cost"). On CUDA it is torch's default already.
    """
    decay, no_decay = [], []
    for module in modules:
        for parameter in module.parameters():
            if not parameter.requires_grad:
                continue
            if parameter.dim() < 2 or getattr(parameter, "_no_weight_decay", False):
                no_decay.append(parameter)
            else:
                decay.append(parameter)
    return torch.optim.AdamW(
        [{"params": decay, "weight_decay": cfg.weight_decay},
         {"params": no_decay, "weight_decay": 0.0}], lr=cfg.lr,
        betas=(float(cfg.betas[0]), float(cfg.betas[1])), foreach=True)



def load_initial_weights(planner: nn.Module, checkpoint: dict[str, Any],
                         cfg: ModelConfig, source: str) -> dict[str, Any]:
    """Load every planner tensor of ``checkpoint`` into ``planner`` (a `Planner` or a
    `CameraPlanner`); tensors it lacks stay fresh.

    This is how a memory planner starts from a base checkpoint: the shared tensors come from
    the base, the memory tensors keep their initialisation. The model configs must agree except
    for the memory fields.

    Returns:
        {"loaded": number of tensors loaded, "fresh": names kept at initialisation}.

    Raises:
        ValueError: the architectures differ, or a checkpoint tensor has no counterpart or a
            different shape or dtype (names listed).
    """
    theirs = checkpoint["config"].get("model", {})
    differences = config_differences(to_dict(cfg), theirs, ignore=_MEMORY_FIELDS)
    if differences:
        raise ValueError(f"--init {source}: the model config differs from this run's in "
                         f"{len(differences)} fields: {differences[:8]}")
    target = planner.state_dict()
    loaded = checkpoint["planner"]
    unknown = [name for name in loaded if name not in target]
    mismatched = [f"{name} {tuple(t.shape)}/{t.dtype} vs {tuple(target[name].shape)}/"
                  f"{target[name].dtype}" for name, t in loaded.items()
                  if name in target and (t.shape != target[name].shape
                                         or t.dtype != target[name].dtype)]
    if unknown or mismatched:
        raise ValueError(f"--init {source}: cannot load its planner: {len(unknown)} tensors "
                         f"unknown to this planner {unknown[:8]}, {len(mismatched)} with another "
                         f"shape or dtype {mismatched[:8]}")
    planner.load_state_dict({**target, **loaded}, strict=True)
    return {"loaded": len(loaded), "fresh": sorted(set(target) - set(loaded))}



# ---------------------------------------------------------------------------------------------
# The loop
# ---------------------------------------------------------------------------------------------


def _split_indices(cache: PlanningCache, split: str | Sequence[str]) -> np.ndarray:
    """Time-ordered sample indices of a split name or of explicit scene names."""
    if isinstance(split, str):
        return cache.split_indices(split)
    return cache.scene_indices(list(split))



def _build_run(cfg: StableDriveConfig, stage: Stage, cache: PlanningCache,
               split: str | Sequence[str], init: Path | None, resume: dict[str, Any] | None,
               context: DistributedContext) -> PlannerRun:
    indices = _split_indices(cache, split)
    segments = scene_segments(cache.arrays["scene_name"][indices], indices,
                              cfg.train.segments_per_scene)
    rows = cfg.train.rows_per_rank(context.world_size)
    sampler = SceneSequentialSampler(segments, rows, rank=context.rank,
                                     world_size=context.world_size, seed=cfg.train.seed)
    # Same seed on every rank: identical initial weights (rank 0's are broadcast anyway).
    torch.manual_seed(cfg.train.seed)
    T, K, C = cfg.model.horizon_steps, cfg.model.num_modes, cfg.model.num_commands
    extra: dict[str, Any] = {"stage": stage.value, "split": split_record(split),
                             "world_size": context.world_size,
                             "batch_size_per_rank": rows}
    init_checkpoint = None
    if resume is not None:
        anchors = resume["planner"]["anchors"]
    elif init is not None:
        init_checkpoint = load_checkpoint(init)
        if init_checkpoint["stage"] == Stage.PERCEPTION.value:
            raise ValueError(f"--init {init}: {PERCEPTION_CHECKPOINT_NOTE}; stage "
                             f"{stage.value!r} of the oracle planner starts from a planner "
                             f"checkpoint (base, smm-init or smm)")
        if init_checkpoint["config"].get("model", {}).get("perception") == "camera":
            raise ValueError(f"--init {init}: a camera planner checkpoint (model.perception="
                             f"camera) cannot start an oracle planner; train with the camera "
                             f"config (--preset camera-smoke) or start from an oracle checkpoint")
        if "anchors" not in init_checkpoint["planner"]:
            raise ValueError(f"--init {init}: its planner has no 'anchors' buffer")
        anchors = init_checkpoint["planner"]["anchors"]
    else:
        anchors = training_anchors(cache, indices, K, cfg.train.seed, C)
        extra["anchors"] = f"k-means on {split} (seed {cfg.train.seed})"
    planner = Planner(cfg.model, anchors)
    scaffold = MotionStageScaffold(cfg.scaffold, T) if stage == Stage.MSTS else None
    if init_checkpoint is not None:
        assert init is not None
        record = load_initial_weights(planner, init_checkpoint, cfg.model, str(init))
        if scaffold is not None and init_checkpoint.get("scaffold"):
            scaffold.load_state_dict(init_checkpoint["scaffold"], strict=True)
            record["scaffold"] = "loaded"
        extra["init"] = {"path": str(Path(init).resolve()), "sha256": file_sha256(init),
                         "stage": init_checkpoint["stage"], "step": init_checkpoint["step"],
                         **record}
    planner.to(context.device)
    if scaffold is not None:
        scaffold.to(context.device)
    modules = [planner] + ([scaffold] if scaffold is not None else [])
    optimizer = build_optimizer(modules, cfg.optim)
    scheduler = build_scheduler(optimizer, cfg.train.steps, cfg.optim)
    memory = planner.initial_memory(rows, device=context.device)
    run = PlannerRun(planner, scaffold, optimizer, scheduler, sampler, memory, extra)
    if resume is not None:
        restore_planner_run(run, resume, context)
    else:
        broadcast_parameters(modules, context)
    return run


def train_oracle(cfg: StableDriveConfig, stage: Stage, cache: PlanningCache, out_dir: Path,
                 init: Path | None, split: str | Sequence[str], context: DistributedContext,
                 resume: dict[str, Any] | None, show_progress: bool, log_samples: bool
                 ) -> TrainResult:
    """Train one oracle planner stage (module docstring); called by `run.train`, which checked
    the stage and config, opened the cache and read the resume checkpoint (None: a fresh
    start)."""
    checkpoint_path = out_dir / CHECKPOINT_NAME
    run = _build_run(cfg, stage, cache, split, init, resume, context)
    start = resume["step"] if resume is not None else 0
    names = MSTS_TERMS if stage == Stage.MSTS else BASE_TERMS
    columns = ["step", "lr", "loss", *names, "grad_norm", "history_valid", "samples_per_s"]
    log = open_step_log(out_dir, cfg, columns, start if resume is not None else None,
                        log_samples, context)
    try:
        first, last, throughput = _loop(run, cfg, stage, cache, names, start, checkpoint_path,
                                        context, log, show_progress, log_samples,
                                        resumed=resume is not None)
    finally:
        if log is not None:
            log.close()
    return TrainResult(checkpoint=checkpoint_path, log=out_dir / LOG_NAME,
                       step=max(start, cfg.train.steps),
                       resumed_from=start if resume is not None else None, first_loss=first,
                       last_loss=last, samples_per_s=throughput)


def _batches(run: PlannerRun, cache: PlanningCache, cfg: StableDriveConfig,
             device: torch.device) -> Iterator[tuple[Any, Any, np.ndarray]]:
    for indices, reset in run.sampler:
        batch, targets = cache.batch(indices, cfg.model.max_agents, cfg.model.max_polylines,
                                     reset=reset)
        yield batch.to(device), targets.to(device), reset


def _loop(run: PlannerRun, cfg: StableDriveConfig, stage: Stage, cache: PlanningCache,
          names: tuple[str, ...], start: int, checkpoint_path: Path,
          context: DistributedContext, log: StepLog | None, show_progress: bool,
          log_samples: bool, resumed: bool) -> tuple[float | None, float | None, float | None]:
    total = cfg.train.steps
    parameters = prepare_parameters(run)
    meter = Meter()
    batches = _batches(run, cache, cfg, context.device)
    progress = progress_bar(context.is_main and show_progress, total=total, initial=start,
                            desc=f"train {stage.value}", unit="step", dynamic_ncols=True)
    with progress:
        for step in range(start + 1, total + 1):
            began = time.perf_counter()
            batch, targets, reset = next(batches)
            output, new_memory = run.planner(batch, run.memory, targets.command)
            if run.scaffold is not None:
                # The GT command's branch alone: all the loss reads, at 1 / C of the cost.
                refined = run.scaffold(output.queries, output.increments,
                                       output.previous_queries, output.history_valid,
                                       targets.command)
                losses = msts_loss(output, refined.increments, refined.phase_logits, targets,
                                   batch.agent_xy, batch.agent_mask, cfg.loss, context)
            else:
                losses = base_loss(output, targets, batch.agent_xy, batch.agent_mask, cfg.loss,
                                   context)
            tokens = list(batch.sample_tokens)
            grad_norm, lr = optimise(run, losses, parameters, cfg, step, tokens, context)
            run.memory = new_memory.detach()
            valid = output.history_valid.detach()
            finish_step(run, cfg, stage, step, names, losses, {"history_valid": valid},
                        valid, tokens, reset, grad_norm, lr, began, checkpoint_path, context,
                        log, progress, log_samples, meter)
    if total == 0 and not resumed:  # smm-init with 0 steps: the initialisation theta_init
        save_run(run, cfg, stage, 0, checkpoint_path, context)
    return meter.first, meter.last, meter.throughput

"""The training engine every stage runs on: run state, optimiser step, checkpoint, resume.

A stage module (`training.loop` for the oracle planner, `training.camera_loop` for the camera
planner, `training.perception.loop` for the camera front end alone) builds its model and data
and owns its step; the engine gives it the rest:

- `PlannerRun`: what one rank trains a planner with (planner, scaffold, optimiser, schedule,
  sampler, carried memory, the checkpoint's "extra" record);
- `optimise`: backward, gradient average over ranks, clipping, one AdamW + schedule step,
  mixed precision through a ``GradScaler``, a non-finite loss stopping every rank;
  `lr_factor` / `build_scheduler`: linear warm-up then cosine annealing;
- `finish_step`: rank-averaged loss terms logged (`step_log.StepLog`), progress bar,
  checkpoint on cadence (`save_run`);
- `save_run` / `restore_planner_run` / `read_resume`: the checkpoint payload (layout below),
  and the checks that a resume continues the same run (`config_differences`);
- `deterministic`: deterministic kernels while training on CPU.

Checkpoint payload (`stabledrive.checkpoint` format): "config", "stage", "step", the run's
weights (`Checkpointed.weights`: "planner" and, for a planner run, "scaffold"), "optimizer",
"scheduler" = {"lr": the LR schedule, "data": per rank `Checkpointed.rank_state` (sampler
position, carried memory or instances)}, "rng" = {"ranks": per rank `capture_rng_state()`},
"extra". The sampler position and memory sit under "scheduler" because the format has no
loop-state key; like the rest of the training state they are dropped by ``retire`` and
excluded by ``merge``.
"""

from __future__ import annotations

import contextlib
import math
import time
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Any, Iterator, Protocol, Sequence

import numpy as np
import torch
from torch import Tensor, nn

from stabledrive.checkpoint import (CheckpointError, Stage, capture_rng_state, load_checkpoint,
                                    restore_rng_state, save_checkpoint)
from stabledrive.config import OptimConfig, StableDriveConfig
from stabledrive.data.sampler import SceneSequentialSampler
from stabledrive.outputs import write_text
from stabledrive.training.distributed import (DistributedContext, all_reduce_mean,
                                              average_gradients, gather_objects)
from stabledrive.training.losses import Losses
from stabledrive.training.scaffold import MotionStageScaffold
from stabledrive.training.step_log import Meter, StepLog, sample_rows
from stabledrive.types import MemoryState

__all__ = [
    "CHECKPOINT_NAME", "CONFIG_NAME", "RESUME_IGNORED", "Checkpointed", "NonFiniteLossError",
    "PlannerRun", "Stepped", "TrainResult", "build_scheduler", "config_differences",
    "deterministic", "finish_step", "lr_factor", "memory_tensors", "open_step_log", "optimise",
    "prepare_parameters", "read_resume", "restore_planner_run", "save_run", "split_record",
]

CHECKPOINT_NAME = "checkpoint.pt"
CONFIG_NAME = "config.json"
#: Fields that do not change the trained weights and may differ on resume.
RESUME_IGNORED = ("train.log_every", "train.checkpoint_every")
#: Fields added after checkpoints were written: absent from an older one means this value.
_ADDED_FIELDS = {"train.amp": "none"}


class NonFiniteLossError(ValueError):
    """The loss or gradient norm of a step is NaN or infinite; training stops, nothing saved."""


@dataclass(frozen=True)
class TrainResult:
    """What a planner stage's training call did.

    Attributes:
        checkpoint: the written ``DIR/checkpoint.pt``.
        log: ``DIR/train_log.csv``.
        step: optimiser steps taken in total.
        resumed_from: the step the run resumed from, or None for a fresh start.
        first_loss, last_loss: the rank-averaged total loss of the first and last step of this
            call (None when it took no step).
        samples_per_s: mean training throughput of this call, all ranks together (None when it
            took no step).
    """

    checkpoint: Path
    log: Path
    step: int
    resumed_from: int | None
    first_loss: float | None
    last_loss: float | None
    samples_per_s: float | None


# ---------------------------------------------------------------------------------------------
# Config checks and the schedule
# ---------------------------------------------------------------------------------------------


def _flatten(tree: Any, prefix: str = "") -> dict[str, Any]:
    if isinstance(tree, dict):
        flat: dict[str, Any] = {}
        for key, value in tree.items():
            flat.update(_flatten(value, f"{prefix}{key}."))
        return flat
    return {prefix[:-1]: list(tree) if isinstance(tree, tuple) else tree}


def config_differences(mine: dict[str, Any], theirs: dict[str, Any],
                       ignore: tuple[str, ...] = ()) -> list[str]:
    """The dotted fields where two config dicts differ, one line each ("f: theirs in the
    checkpoint, mine here"), sorted; ``ignore`` fields and fields added since ``theirs`` was
    written (at their default) do not count."""
    a = {**_ADDED_FIELDS, **_flatten(mine)}
    b = {**_ADDED_FIELDS, **_flatten(theirs)}
    return [f"{key}: {b.get(key, '<absent>')!r} in the checkpoint, {a.get(key, '<absent>')!r} "
            "here" for key in sorted(set(a) | set(b))
            if key not in ignore and a.get(key) != b.get(key)]


def split_record(split: str | Sequence[str]) -> str | list[str]:
    """A split as a checkpoint records it: the split name, or the list of scene names."""
    return split if isinstance(split, str) else list(split)


def lr_factor(step: int, total_steps: int, cfg: OptimConfig) -> float:
    """Multiplier of ``cfg.lr`` for the 0-based optimiser step ``step``.

    Linear warm-up over ``warmup_steps`` (step 0 gets 1/warmup), then cosine annealing from 1 to
    ``min_lr_ratio`` at ``total_steps``.
    """
    warmup = min(cfg.warmup_steps, total_steps)
    if step < warmup:
        return (step + 1) / warmup
    progress = min(1.0, (step - warmup) / max(1, total_steps - warmup))
    return cfg.min_lr_ratio + (1 - cfg.min_lr_ratio) * 0.5 * (1 + math.cos(math.pi * progress))


def build_scheduler(optimizer: torch.optim.Optimizer, total_steps: int,
                    cfg: OptimConfig) -> torch.optim.lr_scheduler.LambdaLR:
    """The `lr_factor` schedule of every parameter group of ``optimizer``."""
    return torch.optim.lr_scheduler.LambdaLR(
        optimizer, lambda step: lr_factor(step, total_steps, cfg))


@contextlib.contextmanager
def deterministic(enabled: bool) -> Iterator[None]:
    """Deterministic kernels while training on CPU; the caller's setting is restored after."""
    before = torch.are_deterministic_algorithms_enabled()
    torch.use_deterministic_algorithms(enabled or before)
    try:
        yield
    finally:
        torch.use_deterministic_algorithms(before)


# ---------------------------------------------------------------------------------------------
# The run and its checkpoint
# ---------------------------------------------------------------------------------------------


class Stepped(Protocol):
    """What `optimise` steps: an optimiser and its schedule."""

    @property
    def optimizer(self) -> torch.optim.Optimizer: ...

    @property
    def scheduler(self) -> torch.optim.lr_scheduler.LRScheduler: ...


class Checkpointed(Stepped, Protocol):
    """What `save_run` writes: a `Stepped` run with weights, per-rank state and a record."""

    extra: dict[str, Any]

    def weights(self) -> dict[str, Any]:
        """The payload's weight entries ("planner", and "scaffold" for a planner run)."""
        ...

    def rank_state(self) -> dict[str, Any]:
        """This rank's loop state: sampler position, carried memory or instances."""
        ...


@dataclass
class PlannerRun:
    """Everything one rank trains a planner (oracle or camera) with.

    Attributes:
        planner: a `Planner`, or a `CameraPlanner` (its state dict is the checkpoint's
            "planner").
        scaffold: the MSTS scaffold (stage msts), else None.
        optimizer, scheduler: AdamW and its `build_scheduler` schedule.
        sampler: this rank's scene-sequential sampler.
        memory: the rows' memory carried into the next step (detached).
        extra: the checkpoint's "extra" record (stage, split, world size, init, last loss).
    """

    planner: nn.Module
    scaffold: MotionStageScaffold | None
    optimizer: torch.optim.AdamW
    scheduler: torch.optim.lr_scheduler.LambdaLR
    sampler: SceneSequentialSampler
    memory: MemoryState
    extra: dict[str, Any]

    @property
    def modules(self) -> list[nn.Module]:
        """The trained modules: the planner and the scaffold if any."""
        return [self.planner] + ([self.scaffold] if self.scaffold is not None else [])

    def parameters(self) -> list[nn.Parameter]:
        """The trainable parameters of `modules`, in order."""
        return [p for module in self.modules for p in module.parameters() if p.requires_grad]

    def weights(self) -> dict[str, Any]:
        """"planner" and "scaffold" (None without one) state dicts, on the CPU."""
        return {"planner": {k: v.detach().cpu() for k, v in self.planner.state_dict().items()},
                "scaffold": None if self.scaffold is None else
                {k: v.detach().cpu() for k, v in self.scaffold.state_dict().items()}}

    def rank_state(self) -> dict[str, Any]:
        """This rank's loop state a checkpoint keeps: sampler position, carried memory."""
        return {"sampler": self.sampler.state_dict(), "memory": memory_tensors(self.memory)}


def memory_tensors(memory: MemoryState) -> dict[str, Tensor]:
    """The tensors of a `MemoryState` by field name, detached, on the CPU."""
    return {f.name: getattr(memory, f.name).detach().cpu() for f in fields(memory)}


def restore_planner_run(run: PlannerRun, checkpoint: dict[str, Any],
                        context: DistributedContext) -> None:
    """Load a resume checkpoint into ``run``: weights, optimiser, schedule, this rank's sampler
    position and memory, the "extra" record and this rank's RNG state.

    Raises:
        CheckpointError: an msts run's checkpoint has no scaffold weights.
    """
    run.planner.load_state_dict(checkpoint["planner"], strict=True)
    if run.scaffold is not None:
        if not checkpoint.get("scaffold"):
            raise CheckpointError("resume checkpoint of an msts run has no 'scaffold' weights")
        run.scaffold.load_state_dict(checkpoint["scaffold"], strict=True)
    run.optimizer.load_state_dict(checkpoint["optimizer"])
    schedule = checkpoint["scheduler"]
    run.scheduler.load_state_dict(schedule["lr"])
    data = schedule["data"][context.rank]
    run.sampler.load_state_dict(data["sampler"])
    run.memory = MemoryState(**data["memory"]).to(context.device)
    run.extra = dict(checkpoint.get("extra", {}))
    restore_rng_state(checkpoint["rng"]["ranks"][context.rank])


def save_run(run: Checkpointed, cfg: StableDriveConfig, stage: Stage, step: int, path: Path,
             context: DistributedContext) -> None:
    """Rank 0 writes the checkpoint (atomically) with every rank's loop state and RNG
    (module docstring). Collective: every rank must call it."""
    states = gather_objects(run.rank_state(), context)
    rngs = gather_objects(capture_rng_state(), context)
    if not context.is_main:
        return
    save_checkpoint(path, {
        "config": cfg.to_dict(), "stage": stage.value, "step": step, **run.weights(),
        "optimizer": run.optimizer.state_dict(),
        "scheduler": {"lr": run.scheduler.state_dict(), "data": states},
        "rng": {"ranks": rngs},
        "extra": run.extra,
    })


def read_resume(path: Path, cfg: StableDriveConfig, stage: Stage, split: str | Sequence[str],
                context: DistributedContext, sections: tuple[str, ...]
                ) -> dict[str, Any] | None:
    """The checkpoint at ``path`` to resume from, or None when there is none.

    Args:
        sections: the config sections that decide the stage's weights; the checkpoint must
            match them except for `RESUME_IGNORED`.

    Raises:
        ValueError: it was written with another config, stage, split or number of ranks.
        CheckpointError: it has no training state (retired or merged), or is corrupt.
    """
    if not path.exists():
        return None
    checkpoint = load_checkpoint(path, map_location="cpu")
    mine = {k: v for k, v in cfg.to_dict().items() if k in sections}
    theirs = {k: v for k, v in checkpoint["config"].items() if k in sections}
    differences = config_differences(mine, theirs, ignore=RESUME_IGNORED)
    if differences:
        raise ValueError(f"cannot resume from {path}: it was written with another config "
                         f"({len(differences)} differences: {differences[:8]}); use another "
                         "--out directory or the same settings")
    if checkpoint["stage"] != stage.value:
        raise ValueError(f"cannot resume from {path}: it is a {checkpoint['stage']!r} run, "
                         f"this is {stage.value!r}")
    trained_on = checkpoint.get("extra", {}).get("split")
    if trained_on != split_record(split):
        raise ValueError(f"cannot resume from {path}: it trained on split {trained_on!r}, "
                         f"this run on {split_record(split)!r}")
    for key in ("optimizer", "scheduler", "rng"):
        if not checkpoint.get(key):
            raise CheckpointError(f"cannot resume from {path}: it has no {key!r} state "
                                  "(a retired or merged checkpoint cannot be resumed)")
    saved_ranks = len(checkpoint["scheduler"]["data"])
    if saved_ranks != context.world_size:
        raise ValueError(f"cannot resume from {path}: it was trained by {saved_ranks} ranks, "
                         f"this run has {context.world_size}")
    return checkpoint


def open_step_log(out_dir: Path, cfg: StableDriveConfig, columns: list[str],
                  resume_step: int | None, log_samples: bool,
                  context: DistributedContext) -> StepLog | None:
    """On rank 0: create DIR, write ``DIR/config.json`` and open the `StepLog` (rows up to
    ``resume_step`` kept; None: a fresh start). None on the other ranks."""
    if not context.is_main:
        return None
    out_dir.mkdir(parents=True, exist_ok=True)
    write_text(out_dir / CONFIG_NAME, cfg.to_json() + "\n")
    return StepLog(out_dir, columns, resume_step, log_samples)


# ---------------------------------------------------------------------------------------------
# One step
# ---------------------------------------------------------------------------------------------


def prepare_parameters(run: PlannerRun) -> list[nn.Parameter]:
    """The run's trainable parameters, each with a gradient tensor, modules in train mode.

    Every parameter gets a gradient tensor (zero where a step does not use it), so all ranks
    reduce the same layout and AdamW treats used and unused parameters alike on every rank.
    """
    parameters = run.parameters()
    for parameter in parameters:
        if parameter.grad is None:
            parameter.grad = torch.zeros_like(parameter)
    for module in run.modules:
        module.train()
    return parameters


def optimise(run: Stepped, losses: Losses, parameters: list[nn.Parameter],
             cfg: StableDriveConfig, step: int, tokens: list[str],
             context: DistributedContext, average: bool = True,
             scaler: Any = None) -> tuple[Tensor, float]:
    """Backward, gradient average over ranks (``average``: not under DDP, which averages during
    the backward pass), clipping and one AdamW + schedule step. With a ``GradScaler`` (fp16) the
    loss is scaled and a step with an overflowed gradient is skipped by the scaler.

    Returns:
        the gradient norm before clipping and the step's learning rate (of the last parameter
        group: the camera planner's first groups are the ResNet's).

    Raises:
        NonFiniteLossError: on every rank, when any rank's loss (or, without a scaler, gradient
            norm) is not finite.
    """
    _check_finite(losses.total.detach(), "loss", step, tokens, context)
    run.optimizer.zero_grad(set_to_none=False)
    if scaler is not None:
        scaler.scale(losses.total).backward()
        scaler.unscale_(run.optimizer)
    else:
        losses.total.backward()
    if average:
        average_gradients(parameters, context)
    grad_norm = torch.nn.utils.clip_grad_norm_(parameters, cfg.optim.grad_clip_norm)
    if scaler is None:
        _check_finite(grad_norm.detach(), "gradient norm", step, tokens, context)
    lr = run.optimizer.param_groups[-1]["lr"]
    if scaler is not None:
        scaler.step(run.optimizer)
        scaler.update()
    else:
        run.optimizer.step()
    run.scheduler.step()
    return grad_norm, lr


def _check_finite(values: Tensor, what: str, step: int, tokens: list[str],
                  context: DistributedContext) -> None:
    """Raise on every rank when any rank's values are not finite (a collective when DDP)."""
    mine = bool(torch.isfinite(values).all())
    if context.is_distributed:
        any_bad = all_reduce_mean(torch.tensor([0.0 if mine else 1.0], device=values.device),
                                  context)
        if float(any_bad) == 0.0:
            return
    elif mine:
        return
    flags = gather_objects((mine, tokens), context)
    bad = [(rank, rank_tokens) for rank, (ok, rank_tokens) in enumerate(flags) if not ok]
    if bad:
        details = "; ".join(f"rank {rank}: sample tokens {rank_tokens}"
                            for rank, rank_tokens in bad)
        raise NonFiniteLossError(f"non-finite {what} at step {step} ({details}); stopped "
                                 "without saving, the last checkpoint is kept")


def finish_step(run: Checkpointed, cfg: StableDriveConfig, stage: Stage, step: int,
                names: tuple[str, ...], losses: Losses, fractions: dict[str, Tensor],
                valid: Tensor, tokens: list[str], reset: np.ndarray, grad_norm: Tensor,
                lr: float, began: float, checkpoint_path: Path,
                context: DistributedContext, log: StepLog | None, progress: Any,
                log_samples: bool, meter: Meter) -> None:
    """Reduce and log a finished step, advance the progress bar, checkpoint on cadence.

    Args:
        names: the logged loss terms (keys of ``losses.terms``), in column order.
        fractions: (B,) bool per-row flags logged as their rank mean (e.g. history_valid).
        valid: (B,) bool the row used carried state (``train_samples.csv``'s history_valid).
        tokens, reset: this rank's B sample tokens and (B,) reset flags.
        began: `time.perf_counter` at the start of the step (samples_per_s).
        progress: the tqdm bar (or its stand-in) of the call.
    """
    terms = torch.stack([losses.total.detach()] + [losses.terms[n].detach() for n in names])
    reduced = all_reduce_mean(torch.cat([terms] + [
        flag.detach().float().mean()[None] for flag in fractions.values()]), context).cpu()
    samples = (sample_rows(step, tokens, reset, valid.cpu(), context)
               if log_samples else None)
    seconds = time.perf_counter() - began
    rate = len(tokens) * context.world_size / seconds
    loss_value = float(reduced[0])
    meter.add(loss_value, seconds, len(tokens) * context.world_size)
    if log is not None:
        count = len(names)
        row = {"step": step, "lr": lr, "loss": loss_value,
               **{n: float(v) for n, v in zip(names, reduced[1:1 + count], strict=True)},
               "grad_norm": float(grad_norm),
               **{n: float(v) for n, v in zip(fractions, reduced[1 + count:], strict=True)},
               "samples_per_s": rate}
        log.write(row, samples, tensorboard=step % cfg.train.log_every == 0)
        if step % cfg.train.log_every == 0:
            progress.set_postfix(loss=f"{loss_value:.3f}", refresh=False)
    progress.update(1)
    if step % cfg.train.checkpoint_every == 0 or step == cfg.train.steps:
        run.extra.update({"last_loss": loss_value})
        save_run(run, cfg, stage, step, checkpoint_path, context)

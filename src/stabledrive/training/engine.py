"""The training engine every stage runs on: one optimiser step, its log line, the checkpoint
cadence, the schedule and determinism.

A stage module (`training.loop` for the oracle planner, `training.camera_loop` for the camera
planner, `training.perception.loop` for the camera front end alone) builds its model, data and
run (`run_state`) and owns its forward pass; the engine gives it the rest:

- `optimise`: backward, gradient average over ranks, clipping, one AdamW + schedule step,
  mixed precision through a ``GradScaler``, a non-finite loss stopping every rank;
  `lr_factor` / `build_scheduler`: linear warm-up then cosine annealing;
- `finish_step`: rank-averaged loss terms logged (`step_log.StepLog`), progress bar,
  checkpoint on cadence (`run_state.save_run`), then the tests' fault-injection hook
  (`fault_injection`);
- `open_step_log`: ``DIR/config.json`` and the step log on rank 0;
- `deterministic`: deterministic kernels while training on CPU.
"""

from __future__ import annotations

import contextlib
import math
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterator

import numpy as np
import torch
from torch import Tensor, nn

from stabledrive.checkpoint import Stage
from stabledrive.config import OptimConfig, StableDriveConfig
from stabledrive.outputs import write_text
from stabledrive.training.distributed import (DistributedContext, all_reduce_mean,
                                              average_gradients, gather_objects)
from stabledrive.training.fault_injection import kill_if_requested
from stabledrive.training.losses import Losses
from stabledrive.training.run_state import (CHECKPOINT_NAME, Checkpointed, PlannerRun, Stepped,
                                            save_run)
from stabledrive.training.step_log import LOG_NAME, Meter, StepLog, sample_rows

__all__ = ["CONFIG_NAME", "NonFiniteLossError", "TrainResult", "build_scheduler",
           "deterministic", "finish_step", "lr_factor", "open_step_log", "optimise",
           "prepare_parameters"]

CONFIG_NAME = "config.json"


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

    @classmethod
    def of_run(cls, out_dir: Path, steps: int, start: int, resumed: bool,
               meter: Meter) -> TrainResult:
        """The result of a stage call in ``out_dir`` that ran from step ``start`` (a resume
        when ``resumed``) to ``steps``, its losses and throughput from ``meter``."""
        return cls(checkpoint=out_dir / CHECKPOINT_NAME, log=out_dir / LOG_NAME,
                   step=max(start, steps), resumed_from=start if resumed else None,
                   first_loss=meter.first, last_loss=meter.last,
                   samples_per_s=meter.throughput)


# ---------------------------------------------------------------------------------------------
# The schedule, determinism, the log
# ---------------------------------------------------------------------------------------------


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
        values, shares = reduced[1:1 + count], reduced[1 + count:]
        # (no zip(strict=): the NAVSIM agent path runs on Python 3.9)
        assert len(values) == count and len(shares) == len(fractions)
        row = {"step": step, "lr": lr, "loss": loss_value,
               **{n: float(v) for n, v in zip(names, values)},
               "grad_norm": float(grad_norm),
               **{n: float(v) for n, v in zip(fractions, shares)},
               "samples_per_s": rate}
        log.write(row, samples, tensorboard=step % cfg.train.log_every == 0)
        if step % cfg.train.log_every == 0:
            progress.set_postfix(loss=f"{loss_value:.3f}", refresh=False)
    progress.update(1)
    if step % cfg.train.checkpoint_every == 0 or step == cfg.train.steps:
        run.extra.update({"last_loss": loss_value})
        save_run(run, cfg, stage, step, checkpoint_path, context)
    kill_if_requested(checkpoint_path.parent, step, context.rank)  # tests only: see module

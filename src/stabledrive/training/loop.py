"""The training loop of every protocol stage (SPEC §4), with exact resume and torchrun DDP.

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

Checkpoint payload (`stabledrive.checkpoint` format): "planner" and "scaffold" state dicts of
the unwrapped modules, "optimizer", "scheduler" = {"lr": the LR schedule, "data": per rank
{"sampler": position of its SceneSequentialSampler, "memory": the MemoryState tensors carried
into the next step}}, "rng" = {"ranks": per rank `capture_rng_state()`}, and "extra" (world
size, initialisation record, losses). The sampler position and memory sit under "scheduler"
because the format has no loop-state key; like the rest of the training state they are
dropped by ``retire`` and excluded by ``merge``. Resuming restores all of it, so on CPU steps
after a resume equal an uninterrupted run bit for bit. A resume needs the same config in the
sections that decide the weights (`RESUME_SECTIONS`; logging and checkpoint cadence may
differ), the same stage, split and number of ranks.
"""

from __future__ import annotations

import contextlib
import csv
import io
import math
import os
import time
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Any, Iterator, Protocol, Sequence

import numpy as np
import torch
from torch import Tensor, nn

from stabledrive.checkpoint import (CheckpointError, Stage, capture_rng_state, file_sha256,
                                    load_checkpoint, restore_rng_state, save_checkpoint)
from stabledrive.config import (MemoryKind, ModelConfig, OptimConfig, Perception, Precision,
                                StableDriveConfig, to_dict, with_overrides)
from stabledrive.data.cache import PlanningCache
from stabledrive.data.sampler import SceneSequentialSampler, scene_segments
from stabledrive.models.anchors import training_anchors
from stabledrive.models.planner import Planner
from stabledrive.progress import progress_bar
from stabledrive.training.distributed import (DistributedContext, all_reduce_mean,
                                              average_gradients, broadcast_parameters,
                                              gather_objects)
from stabledrive.training.losses import Losses, base_loss, msts_loss
from stabledrive.training.scaffold import MotionStageScaffold
from stabledrive.types import MemoryState

__all__ = [
    "CHECKPOINT_NAME", "LOG_NAME", "NonFiniteLossError", "STAGE_MEMORY", "TRAINABLE_STAGES",
    "TrainResult", "build_optimizer", "build_scheduler", "config_for_stage",
    "load_initial_weights", "lr_factor", "read_log", "train",
]

CHECKPOINT_NAME = "checkpoint.pt"
CONFIG_NAME = "config.json"
LOG_NAME = "train_log.csv"
SAMPLES_NAME = "train_samples.csv"

#: The memory each training stage's planner uses.
STAGE_MEMORY: dict[Stage, MemoryKind] = {
    Stage.BASE: MemoryKind.NONE, Stage.SMM_INIT: MemoryKind.SMM, Stage.SMM: MemoryKind.SMM,
    Stage.MSTS: MemoryKind.SMM, Stage.MOMENTUM: MemoryKind.MOMENTUM,
}
TRAINABLE_STAGES = tuple(STAGE_MEMORY)

BASE_TERMS = ("base", "plan_cls", "plan_reg", "agent_reg", "agent_cls")
MSTS_TERMS = BASE_TERMS + ("phase", "far", "long", "long_y", "long_vy", "long_ay")
#: Config sections that decide a training run's result: a resume must match them exactly.
RESUME_SECTIONS = ("data", "model", "scaffold", "loss", "optim", "train")
#: Fields that do not change the trained weights and may differ on resume.
RESUME_IGNORED = ("train.log_every", "train.checkpoint_every")
# Model fields a stage may change relative to its initialisation checkpoint: the memory (a
# base planner has none, so its memory Mamba shape is free too).
_MEMORY_FIELDS = ("memory", "history_frames", "memory_alpha_init", "mamba.d_state",
                  "mamba.d_conv", "mamba.expand")


class NonFiniteLossError(ValueError):
    """The loss or gradient norm of a step is NaN or infinite; training stops, nothing saved."""


@dataclass(frozen=True)
class TrainResult:
    """What a `train` call did.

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
# Configuration of a stage
# ---------------------------------------------------------------------------------------------


def config_for_stage(cfg: StableDriveConfig, stage: Stage | str,
                     overrides: Sequence[str] = ()) -> StableDriveConfig:
    """The resolved config of a stage: the stage's memory kind, then the user's overrides.

    Raises:
        ValueError: an override sets ``model.memory`` to another kind than the stage trains.
    """
    stage = Stage(stage)
    if stage not in STAGE_MEMORY:
        raise ValueError(f"stage {stage.value!r} is not a training stage; use one of "
                         f"{[s.value for s in TRAINABLE_STAGES]}")
    memory = STAGE_MEMORY[stage]
    extra = ["model.history_frames=1"] if memory == MemoryKind.NONE else []
    resolved = with_overrides(cfg, [f"model.memory={memory.value}", *extra, *overrides])
    if resolved.model.memory != memory:
        raise ValueError(f"stage {stage.value!r} trains a planner with model.memory="
                         f"{memory.value!r}; the override model.memory="
                         f"{resolved.model.memory.value!r} contradicts it")
    return resolved


def _flatten(tree: Any, prefix: str = "") -> dict[str, Any]:
    if isinstance(tree, dict):
        flat: dict[str, Any] = {}
        for key, value in tree.items():
            flat.update(_flatten(value, f"{prefix}{key}."))
        return flat
    return {prefix[:-1]: list(tree) if isinstance(tree, tuple) else tree}


#: Fields added after checkpoints were written: absent from an older one means this value.
_ADDED_FIELDS = {"train.amp": "none"}


def _config_differences(mine: dict[str, Any], theirs: dict[str, Any],
                        ignore: tuple[str, ...] = ()) -> list[str]:
    a = {**_ADDED_FIELDS, **_flatten(mine)}
    b = {**_ADDED_FIELDS, **_flatten(theirs)}
    return [f"{key}: {b.get(key, '<absent>')!r} in the checkpoint, {a.get(key, '<absent>')!r} "
            "here" for key in sorted(set(a) | set(b))
            if key not in ignore and a.get(key) != b.get(key)]


# ---------------------------------------------------------------------------------------------
# Optimiser and schedule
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


def build_optimizer(modules: Sequence[nn.Module], cfg: OptimConfig) -> torch.optim.AdamW:
    """AdamW; weight decay only on matrices (not on biases, norms, scales or SSM A_log / D)."""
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
        betas=(float(cfg.betas[0]), float(cfg.betas[1])))


def build_scheduler(optimizer: torch.optim.Optimizer, total_steps: int,
                    cfg: OptimConfig) -> torch.optim.lr_scheduler.LambdaLR:
    return torch.optim.lr_scheduler.LambdaLR(
        optimizer, lambda step: lr_factor(step, total_steps, cfg))


# ---------------------------------------------------------------------------------------------
# Initialisation from another stage
# ---------------------------------------------------------------------------------------------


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
    differences = _config_differences(to_dict(cfg), theirs, ignore=_MEMORY_FIELDS)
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
# Logging
# ---------------------------------------------------------------------------------------------


class _StepLog:
    """The per-step CSV (and TensorBoard when installed), written by rank 0 only."""

    def __init__(self, out_dir: Path, columns: list[str], resume_step: int | None,
                 log_samples: bool) -> None:
        self.path = out_dir / LOG_NAME
        self.columns = columns
        self.samples_path = out_dir / SAMPLES_NAME if log_samples else None
        for path, header in ((self.path, columns), (self.samples_path, _SAMPLE_COLUMNS)):
            if path is not None:
                _keep_rows_up_to(path, header, resume_step)
        self.file = open(self.path, "a", newline="")
        self.samples = open(self.samples_path, "a", newline="") if self.samples_path else None
        self.tensorboard = _tensorboard_writer(out_dir / "tensorboard")

    def write(self, row: dict[str, float], samples: list[list[Any]] | None,
              tensorboard: bool) -> None:
        """One step's row (every step) and, when ``tensorboard``, its TensorBoard scalars."""
        csv.writer(self.file).writerow([_fmt(row[c]) for c in self.columns])
        self.file.flush()  # a killed run keeps every finished step's row
        if self.samples is not None and samples is not None:
            csv.writer(self.samples).writerows(samples)
            self.samples.flush()
        if self.tensorboard is not None and tensorboard:
            for name, value in row.items():
                if name != "step":
                    self.tensorboard.add_scalar(f"train/{name}", value, int(row["step"]))

    def close(self) -> None:
        self.file.close()
        if self.samples is not None:
            self.samples.close()
        if self.tensorboard is not None:
            self.tensorboard.close()


_SAMPLE_COLUMNS = ["step", "rank", "row", "sample_token", "reset", "history_valid"]


def _fmt(value: float) -> str:
    return str(int(value)) if float(value).is_integer() and abs(value) < 2**53 else repr(value)


def _tensorboard_writer(path: Path) -> Any:
    try:
        from torch.utils.tensorboard import SummaryWriter
    except ImportError:  # tensorboard is optional
        return None
    return SummaryWriter(str(path))


def _keep_rows_up_to(path: Path, header: list[str], step: int | None) -> None:
    """Start ``path`` afresh, or (on resume) keep its rows up to ``step``: a killed run may
    have logged steps after its last checkpoint, which the resumed run repeats."""
    rows: list[list[str]] = []
    if step is not None and path.is_file():
        with open(path, newline="") as handle:
            reader = csv.reader(handle)
            found = next(reader, None)
            if found != header:
                raise ValueError(f"{path}: columns {found} differ from this run's {header}")
            rows = [row for row in reader if row and int(row[0]) <= step]
    buffer = io.StringIO()
    writer = csv.writer(buffer)
    writer.writerow(header)
    writer.writerows(rows)
    _write_text_atomically(path, buffer.getvalue())


def _write_text_atomically(path: Path, text: str) -> None:
    temporary = path.with_name(f".{path.name}.tmp")
    temporary.write_text(text)
    os.replace(temporary, path)


# ---------------------------------------------------------------------------------------------
# The loop
# ---------------------------------------------------------------------------------------------


@dataclass
class _Run:
    """Everything one rank trains with."""

    planner: nn.Module  # a Planner, or a CameraPlanner (camera_loop)
    scaffold: MotionStageScaffold | None
    optimizer: torch.optim.AdamW
    scheduler: torch.optim.lr_scheduler.LambdaLR
    sampler: SceneSequentialSampler
    memory: MemoryState
    extra: dict[str, Any]

    @property
    def modules(self) -> list[nn.Module]:
        return [self.planner] + ([self.scaffold] if self.scaffold is not None else [])

    def parameters(self) -> list[nn.Parameter]:
        return [p for module in self.modules for p in module.parameters() if p.requires_grad]

    def rank_state(self) -> dict[str, Any]:
        """This rank's loop state a checkpoint keeps: sampler position, carried memory."""
        return {"sampler": self.sampler.state_dict(), "memory": _memory_tensors(self.memory)}


def _memory_tensors(memory: MemoryState) -> dict[str, Tensor]:
    return {f.name: getattr(memory, f.name).detach().cpu() for f in fields(memory)}


def _split_indices(cache: PlanningCache, split: str | Sequence[str]) -> np.ndarray:
    """Time-ordered sample indices of a split name or of explicit scene names."""
    if isinstance(split, str):
        return cache.split_indices(split)
    return cache.scene_indices(list(split))


def _split_record(split: str | Sequence[str]) -> str | list[str]:
    return split if isinstance(split, str) else list(split)


def _build_run(cfg: StableDriveConfig, stage: Stage, cache: PlanningCache,
               split: str | Sequence[str], init: Path | None, resume: dict[str, Any] | None,
               context: DistributedContext) -> _Run:
    indices = _split_indices(cache, split)
    segments = scene_segments(cache.arrays["scene_name"][indices], indices,
                              cfg.train.segments_per_scene)
    rows = cfg.train.rows_per_rank(context.world_size)
    sampler = SceneSequentialSampler(segments, rows, rank=context.rank,
                                     world_size=context.world_size, seed=cfg.train.seed)
    # Same seed on every rank: identical initial weights (rank 0's are broadcast anyway).
    torch.manual_seed(cfg.train.seed)
    T, K, C = cfg.model.horizon_steps, cfg.model.num_modes, cfg.model.num_commands
    extra: dict[str, Any] = {"stage": stage.value, "split": _split_record(split),
                             "world_size": context.world_size,
                             "batch_size_per_rank": rows}
    init_checkpoint = None
    if resume is not None:
        anchors = resume["planner"]["anchors"]
    elif init is not None:
        init_checkpoint = load_checkpoint(init)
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
    run = _Run(planner, scaffold, optimizer, scheduler, sampler, memory, extra)
    if resume is not None:
        _restore(run, resume, context)
    else:
        broadcast_parameters(modules, context)
    return run


def _restore(run: _Run, checkpoint: dict[str, Any], context: DistributedContext) -> None:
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


def _payload(run: _Run, cfg: StableDriveConfig, stage: Stage, step: int,
             context: DistributedContext) -> dict[str, Any] | None:
    """The checkpoint (on rank 0; None elsewhere). Collective: every rank must call it."""
    states = gather_objects(run.rank_state(), context)
    rngs = gather_objects(capture_rng_state(), context)
    if not context.is_main:
        return None
    return {
        "config": cfg.to_dict(), "stage": stage.value, "step": step,
        "planner": {k: v.detach().cpu() for k, v in run.planner.state_dict().items()},
        "scaffold": None if run.scaffold is None else
        {k: v.detach().cpu() for k, v in run.scaffold.state_dict().items()},
        "optimizer": run.optimizer.state_dict(),
        "scheduler": {"lr": run.scheduler.state_dict(), "data": states},
        "rng": {"ranks": rngs},
        "extra": run.extra,
    }


def _read_resume(path: Path, cfg: StableDriveConfig, stage: Stage, split: str | Sequence[str],
                 context: DistributedContext, sections: tuple[str, ...] = RESUME_SECTIONS
                 ) -> dict[str, Any] | None:
    if not path.exists():
        return None
    checkpoint = load_checkpoint(path, map_location="cpu")
    mine = {k: v for k, v in cfg.to_dict().items() if k in sections}
    theirs = {k: v for k, v in checkpoint["config"].items() if k in sections}
    differences = _config_differences(mine, theirs, ignore=RESUME_IGNORED)
    if differences:
        raise ValueError(f"cannot resume from {path}: it was written with another config "
                         f"({len(differences)} differences: {differences[:8]}); use another "
                         "--out directory or the same settings")
    if checkpoint["stage"] != stage.value:
        raise ValueError(f"cannot resume from {path}: it is a {checkpoint['stage']!r} run, "
                         f"this is {stage.value!r}")
    trained_on = checkpoint.get("extra", {}).get("split")
    if trained_on != _split_record(split):
        raise ValueError(f"cannot resume from {path}: it trained on split {trained_on!r}, "
                         f"this run on {_split_record(split)!r}")
    for key in ("optimizer", "scheduler", "rng"):
        if not checkpoint.get(key):
            raise CheckpointError(f"cannot resume from {path}: it has no {key!r} state "
                                  "(a retired or merged checkpoint cannot be resumed)")
    saved_ranks = len(checkpoint["scheduler"]["data"])
    if saved_ranks != context.world_size:
        raise ValueError(f"cannot resume from {path}: it was trained by {saved_ranks} ranks, "
                         f"this run has {context.world_size}")
    return checkpoint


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


def _terms_vector(losses: Losses, names: tuple[str, ...]) -> Tensor:
    return torch.stack([losses.total.detach()] + [losses.terms[n].detach() for n in names])


def _sample_rows(step: int, tokens: list[str], reset: np.ndarray, valid: Tensor,
                 context: DistributedContext) -> list[list[Any]]:
    mine = [[step, context.rank, row, token, int(reset[row]), int(valid[row])]
            for row, token in enumerate(tokens)]
    return [row for rank_rows in gather_objects(mine, context) for row in rank_rows]


def train(cfg: StableDriveConfig, stage: Stage | str, cache: PlanningCache | str | Path,
          out_dir: str | Path, init: str | Path | None = None,
          split: str | Sequence[str] = "mini_train",
          context: DistributedContext | None = None, show_progress: bool = True,
          log_samples: bool = False, num_workers: int = 0) -> TrainResult:
    """Train one protocol stage for ``cfg.train.steps`` optimiser steps (module docstring).

    With ``cfg.model.perception == camera`` the stage trains the camera planner end to end
    (`camera_loop.train_camera`: images in, perception losses kept); otherwise the oracle
    planner.

    Args:
        cfg: the resolved config (see `config_for_stage`); its ``model.memory`` must be the
            stage's.
        stage: base, smm-init, smm, msts or momentum.
        cache: an open planning cache or its root (opened with ``cfg.data`` checked).
        out_dir: DIR; a ``DIR/checkpoint.pt`` from an earlier run of the same config and stage
            is resumed.
        init: the checkpoint to start from (every stage but base needs one; ignored on resume).
        split: the cache split trained on, or the names of the scenes to train on (a
            cross-validation fold).
        context: the torchrun process context (`distributed.init_distributed`); one process
            when None.
        show_progress: a tqdm bar on rank 0.
        log_samples: also write ``DIR/train_samples.csv``.
        num_workers: camera perception: DataLoader workers decoding the JPEGs (0: this
            process); unused by the oracle planner.

    Raises:
        ValueError: a bad stage/config combination, a missing ``init``, a resume checkpoint of
            another config or stage, or a non-finite loss (`NonFiniteLossError`).
        CheckpointError: a corrupt or unsafe checkpoint file (nothing is overwritten).
    """
    stage = Stage(stage)
    context = context or DistributedContext()
    if stage not in STAGE_MEMORY:
        raise ValueError(f"stage {stage.value!r} is not a training stage")
    if cfg.model.memory != STAGE_MEMORY[stage]:
        raise ValueError(f"stage {stage.value!r} needs model.memory="
                         f"{STAGE_MEMORY[stage].value!r}, the config has "
                         f"{cfg.model.memory.value!r} (use config_for_stage)")
    if cfg.train.amp != Precision.NONE and cfg.model.perception != Perception.CAMERA:
        raise ValueError(f"train.amp={cfg.train.amp.value}: mixed precision is for the camera "
                         "planner (model.perception=camera); the oracle planner trains in "
                         "float32 (train.amp=none)")
    if stage == Stage.MSTS and cfg.loss.far_first_step > cfg.model.horizon_steps:
        # The far-horizon term (steps far_first_step..T) would be empty, i.e. silently off.
        T = cfg.model.horizon_steps
        raise ValueError(f"loss.far_first_step ({cfg.loss.far_first_step}) is past "
                         f"model.horizon_steps ({T}): the MSTS far-horizon loss would cover no "
                         f"step; set loss.far_first_step <= {T} (e.g. {2 * T // 3}, as 8 of 12)")
    out_dir = Path(out_dir)
    checkpoint_path = out_dir / CHECKPOINT_NAME
    sections = RESUME_SECTIONS + (("perception",) if cfg.model.perception == Perception.CAMERA
                                  else ())
    resume = _read_resume(checkpoint_path, cfg, stage, split, context, sections)
    if resume is None and init is None and stage != Stage.BASE:
        raise ValueError(f"stage {stage.value!r} starts from a checkpoint: pass init (--init), "
                         "e.g. the base run's checkpoint.pt")
    if not isinstance(cache, PlanningCache):
        cache = PlanningCache.open(cache, expected=cfg.data)
    elif cache.data_config != cfg.data:
        raise ValueError(f"cache {cache.root} was built with data settings "
                         f"{to_dict(cache.data_config)}, the config has {to_dict(cfg.data)}")
    with _deterministic(context.device.type == "cpu"):
        if cfg.model.perception == Perception.CAMERA:
            from stabledrive.training.camera_loop import train_camera

            return train_camera(cfg, stage, cache, out_dir, Path(init) if init else None, split,
                                context, resume, show_progress, log_samples, num_workers)
        return _train(cfg, stage, cache, out_dir, Path(init) if init else None, split, context,
                      resume, show_progress, log_samples)


@contextlib.contextmanager
def _deterministic(enabled: bool) -> Iterator[None]:
    """Deterministic kernels while training on CPU; the caller's setting is restored after."""
    before = torch.are_deterministic_algorithms_enabled()
    torch.use_deterministic_algorithms(enabled or before)
    try:
        yield
    finally:
        torch.use_deterministic_algorithms(before)


def _train(cfg: StableDriveConfig, stage: Stage, cache: PlanningCache, out_dir: Path,
           init: Path | None, split: str | Sequence[str], context: DistributedContext,
           resume: dict[str, Any] | None, show_progress: bool, log_samples: bool
           ) -> TrainResult:
    checkpoint_path = out_dir / CHECKPOINT_NAME
    run = _build_run(cfg, stage, cache, split, init, resume, context)
    start = resume["step"] if resume is not None else 0
    names = MSTS_TERMS if stage == Stage.MSTS else BASE_TERMS
    log = None
    if context.is_main:
        out_dir.mkdir(parents=True, exist_ok=True)
        _write_text_atomically(out_dir / CONFIG_NAME, cfg.to_json() + "\n")
        columns = ["step", "lr", "loss", *names, "grad_norm", "history_valid", "samples_per_s"]
        log = _StepLog(out_dir, columns, start if resume is not None else None, log_samples)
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


def _batches(run: _Run, cache: PlanningCache, cfg: StableDriveConfig,
             device: torch.device) -> Iterator[tuple[Any, Any, np.ndarray]]:
    for indices, reset in run.sampler:
        batch, targets = cache.batch(indices, cfg.model.max_agents, cfg.model.max_polylines,
                                     reset=reset)
        yield batch.to(device), targets.to(device), reset


def _loop(run: _Run, cfg: StableDriveConfig, stage: Stage, cache: PlanningCache,
          names: tuple[str, ...], start: int, checkpoint_path: Path,
          context: DistributedContext, log: _StepLog | None, show_progress: bool,
          log_samples: bool, resumed: bool) -> tuple[float | None, float | None, float | None]:
    total = cfg.train.steps
    parameters = _prepare_parameters(run)
    meter = _Meter()
    batches = _batches(run, cache, cfg, context.device)
    progress = progress_bar(context.is_main and show_progress, total=total, initial=start,
                            desc=f"train {stage.value}", unit="step", dynamic_ncols=True)
    with progress:
        for step in range(start + 1, total + 1):
            began = time.perf_counter()
            batch, targets, reset = next(batches)
            output, new_memory = run.planner(batch, run.memory, targets.command)
            if run.scaffold is not None:
                refined = run.scaffold(output.queries, output.increments,
                                       output.previous_queries, output.history_valid)
                losses = msts_loss(output, refined.increments, refined.phase_logits, targets,
                                   batch.agent_xy, batch.agent_mask, cfg.loss)
            else:
                losses = base_loss(output, targets, batch.agent_xy, batch.agent_mask, cfg.loss)
            tokens = list(batch.sample_tokens)
            grad_norm, lr = _optimise(run, losses, parameters, cfg, step, tokens, context)
            run.memory = new_memory.detach()
            valid = output.history_valid.detach()
            _finish_step(run, cfg, stage, step, names, losses, {"history_valid": valid},
                         valid, tokens, reset, grad_norm, lr, began, checkpoint_path, context,
                         log, progress, log_samples, meter)
    if total == 0 and not resumed:  # smm-init with 0 steps: the initialisation theta_init
        _save(run, cfg, stage, 0, checkpoint_path, context)
    return meter.first, meter.last, meter.throughput


def _prepare_parameters(run: _Run) -> list[nn.Parameter]:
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


class _Stepped(Protocol):
    """What `_optimise` steps: an optimiser and its schedule (a `_Run`, or the perception
    stage's run)."""

    @property
    def optimizer(self) -> torch.optim.Optimizer: ...

    @property
    def scheduler(self) -> torch.optim.lr_scheduler.LRScheduler: ...


def _optimise(run: _Stepped, losses: Losses, parameters: list[nn.Parameter],
              cfg: StableDriveConfig, step: int, tokens: list[str],
              context: DistributedContext, average: bool = True,
              scaler: Any = None) -> tuple[Tensor, float]:
    """Backward, gradient average over ranks (``average``: not under DDP, which averages during
    the backward pass), clipping and one AdamW + schedule step. With a ``GradScaler`` (fp16) the
    loss is scaled and a step with an overflowed gradient is skipped by the scaler.

    Returns:
        the gradient norm before clipping and the step's learning rate.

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
    lr = run.optimizer.param_groups[-1]["lr"]  # the camera planner's first groups: the ResNet
    if scaler is not None:
        scaler.step(run.optimizer)
        scaler.update()
    else:
        run.optimizer.step()
    run.scheduler.step()
    return grad_norm, lr


@dataclass
class _Meter:
    """First and last logged loss and the mean throughput of one training call."""

    first: float | None = None
    last: float | None = None
    elapsed: float = 0.0
    seen: int = 0

    def add(self, loss: float, seconds: float, samples: int) -> None:
        self.first = loss if self.first is None else self.first
        self.last = loss
        self.elapsed, self.seen = self.elapsed + seconds, self.seen + samples

    @property
    def throughput(self) -> float | None:
        return self.seen / self.elapsed if self.elapsed > 0 else None


def _finish_step(run: _Run, cfg: StableDriveConfig, stage: Stage, step: int,
                 names: tuple[str, ...], losses: Losses, fractions: dict[str, Tensor],
                 valid: Tensor, tokens: list[str], reset: np.ndarray, grad_norm: Tensor,
                 lr: float, began: float, checkpoint_path: Path,
                 context: DistributedContext, log: _StepLog | None, progress: Any,
                 log_samples: bool, meter: _Meter) -> None:
    """Reduce and log a finished step (``fractions``: (B,) bool per-row flags logged as their
    rank mean, e.g. history_valid), advance the progress bar, checkpoint on cadence."""
    reduced = all_reduce_mean(torch.cat([_terms_vector(losses, names)] + [
        flag.detach().float().mean()[None] for flag in fractions.values()]), context).cpu()
    samples = (_sample_rows(step, tokens, reset, valid.cpu(), context)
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
        _save(run, cfg, stage, step, checkpoint_path, context)


def _save(run: _Run, cfg: StableDriveConfig, stage: Stage, step: int, path: Path,
          context: DistributedContext) -> None:
    payload = _payload(run, cfg, stage, step, context)
    if payload is not None:
        save_checkpoint(path, payload)


def read_log(path: str | Path) -> dict[str, np.ndarray]:
    """A ``train_log.csv`` as columns of float64 arrays."""
    with open(path, newline="") as handle:
        rows = list(csv.DictReader(handle))
    if not rows:
        raise ValueError(f"{path}: no logged steps")
    return {name: np.array([float(row[name]) for row in rows]) for name in rows[0]}


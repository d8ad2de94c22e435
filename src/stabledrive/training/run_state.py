"""The run state of a training stage and its checkpoint: what one rank trains with, how it is
saved, restored, and checked before a resume.

- `PlannerRun`: a planner stage's run (planner, scaffold, optimiser, schedule, sampler, carried
  memory, the checkpoint's "extra" record); `Stepped` / `Checkpointed`: what the engine needs
  of any run (the perception stage has its own);
- `save_run` / `restore_planner_run`: the checkpoint payload below, written on rank 0 with
  every rank's loop state and RNG, and loaded back;
- `read_resume`: the checkpoint of ``DIR`` to resume from (rank 0 decides whether there is one,
  every rank loads it), refused with the reason when it was written with another config
  (`config_differences`), stage, split or number of ranks.

Checkpoint payload (`stabledrive.checkpoint` format): "config", "stage", "step", the run's
weights (`Checkpointed.weights`: "planner" and, for a planner run, "scaffold"), "optimizer",
"scheduler" = {"lr": the LR schedule, "data": per rank `Checkpointed.rank_state` (sampler
position, carried memory or instances)}, "rng" = {"ranks": per rank `capture_rng_state()`},
"extra". The sampler position and memory sit under "scheduler" because the format has no
loop-state key; like the rest of the training state they are dropped by ``retire`` and
excluded by ``merge``.
"""

from __future__ import annotations

from dataclasses import dataclass, fields
from pathlib import Path
from typing import Any, Protocol, Sequence

import torch
from torch import Tensor, nn

from stabledrive.checkpoint import (CheckpointError, Stage, capture_rng_state, load_checkpoint,
                                    restore_rng_state, save_checkpoint)
from stabledrive.config import StableDriveConfig
from stabledrive.data.sampler import SceneSequentialSampler
from stabledrive.training.distributed import (DistributedContext, broadcast_object,
                                              gather_objects)
from stabledrive.training.scaffold import MotionStageScaffold
from stabledrive.types import MemoryState

__all__ = ["CHECKPOINT_NAME", "RESUME_IGNORED", "Checkpointed", "PlannerRun", "Stepped",
           "config_differences", "memory_tensors", "read_resume", "restore_planner_run",
           "save_run", "split_record"]

CHECKPOINT_NAME = "checkpoint.pt"
#: Fields that do not change the trained weights and may differ on resume.
RESUME_IGNORED = ("train.log_every", "train.checkpoint_every")
#: Fields added after checkpoints were written: absent from an older one means this value.
_ADDED_FIELDS = {"train.amp": "none"}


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
    # Rank 0 decides whether the stage resumes (every rank must, or none): another rank that
    # cannot see its file, or sees another step, has a RUN_DIR that is not rank 0's.
    if not broadcast_object(path.exists(), context):
        return None
    if not path.exists():
        raise ValueError(f"rank {context.rank}: rank 0 resumes from {path}, which this rank "
                         "cannot see; every rank needs the output folder on a file system "
                         "they share")
    checkpoint = load_checkpoint(path, map_location="cpu")
    steps = gather_objects(checkpoint["step"], context)
    if len(set(steps)) > 1:
        raise ValueError(f"cannot resume from {path}: the ranks read it at different steps "
                         f"{steps} (rank order); every rank needs the output folder on a file "
                         "system they share")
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
    if stage == Stage.MSTS and not checkpoint.get("scaffold"):
        raise CheckpointError(f"cannot resume from {path}: an msts run's checkpoint without "
                              "'scaffold' weights")
    saved_ranks = len(checkpoint["scheduler"]["data"])
    if saved_ranks != context.world_size:
        raise ValueError(f"cannot resume from {path}: it was trained by {saved_ranks} ranks, "
                         f"this run has {context.world_size}")
    return checkpoint


"""`train`: one training stage of a planner, oracle or camera -- the one place that dispatches
on the stage and the perception kind.

    train(cfg, stage, cache, out_dir, ...)
      stage == perception         ->  perception.loop.train_perception (the camera front end
                                      alone: detector + map head, no planner)
      model.perception == oracle  ->  loop.train_oracle        (scene tensors in)
      model.perception == camera  ->  camera_loop.train_camera (six camera images in)
        and perception.architecture == sparsedrive -> sparsedrive.loop.train_sparsedrive
                                      (SparseDrive-S with the planning memory)

The oracle path imports without torchvision (the camera stages need the ``camera`` extra).
"""

from __future__ import annotations

from pathlib import Path
from typing import Sequence

from stabledrive.checkpoint import Stage
from stabledrive.config import (MemoryKind, Perception, Precision, StableDriveConfig, to_dict,
                                with_overrides)
from stabledrive.data.cache import PlanningCache
from stabledrive.training.distributed import DistributedContext
from stabledrive.training.engine import TrainResult, deterministic
from stabledrive.training.host_memory import keep_freed_memory
from stabledrive.training.loop import RESUME_SECTIONS, train_oracle
from stabledrive.training.run_state import CHECKPOINT_NAME, read_resume

__all__ = ["STAGE_MEMORY", "TRAINABLE_STAGES", "config_for_stage", "train"]

#: The memory each training stage's planner uses.
STAGE_MEMORY: dict[Stage, MemoryKind] = {
    Stage.BASE: MemoryKind.NONE, Stage.SMM_INIT: MemoryKind.SMM, Stage.SMM: MemoryKind.SMM,
    Stage.MSTS: MemoryKind.SMM, Stage.MOMENTUM: MemoryKind.MOMENTUM,
}
TRAINABLE_STAGES = tuple(STAGE_MEMORY)


def config_for_stage(cfg: StableDriveConfig, stage: Stage | str,
                     overrides: Sequence[str] = ()) -> StableDriveConfig:
    """The resolved config of a stage: the stage's memory kind (the perception stage: camera
    perception, whatever the preset says, as its checkpoint saves it), then the user's
    overrides.

    Raises:
        ValueError: an override sets ``model.memory`` to another kind than the stage trains,
            or ``model.perception`` to oracle for the perception stage.
    """
    stage = Stage(stage)
    if stage == Stage.PERCEPTION:
        resolved = with_overrides(cfg, [f"model.perception={Perception.CAMERA.value}",
                                        *overrides])
        if resolved.model.perception != Perception.CAMERA:
            raise ValueError("stage 'perception' trains the camera front end "
                             "(model.perception=camera); the override model.perception="
                             f"{resolved.model.perception.value!r} contradicts it")
        return resolved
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


def train(cfg: StableDriveConfig, stage: Stage | str, cache: PlanningCache | str | Path,
          out_dir: str | Path, init: str | Path | None = None,
          split: str | Sequence[str] = "mini_train",
          context: DistributedContext | None = None, show_progress: bool = True,
          log_samples: bool = False, num_workers: int = 0) -> TrainResult:
    """Train one protocol stage for ``cfg.train.steps`` optimiser steps (`loop` docstring).

    With ``cfg.model.perception == camera`` the stage trains the camera planner end to end
    (`camera_loop.train_camera`: images in, perception losses kept); otherwise the oracle
    planner (`loop.train_oracle`).

    Args:
        cfg: the resolved config (see `config_for_stage`); its ``model.memory`` must be the
            stage's.
        stage: base, smm-init, smm, msts or momentum; or perception (the camera front end
            alone, from its config: no ``init``; returns a `PerceptionTrainResult`).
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
    if stage == Stage.PERCEPTION:
        if init is not None:
            raise ValueError("stage 'perception' starts from its config (perception."
                             "backbone_weights), not from an init checkpoint (--init)")
        # Imported here: the front end needs torchvision (the ``camera`` extra).
        from stabledrive.training.perception.loop import train_perception

        return train_perception(cfg, cache, out_dir, split=split, num_workers=num_workers,
                                show_progress=show_progress, context=context,
                                log_samples=log_samples)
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
    if cfg.uses_sparsedrive:
        sections += ("sparsedrive", "sparsedrive_train")
    resume = read_resume(checkpoint_path, cfg, stage, split, context, sections)
    if resume is None and init is None and stage != Stage.BASE:
        raise ValueError(f"stage {stage.value!r} starts from a checkpoint: pass init (--init), "
                         "e.g. the base run's checkpoint.pt")
    if not isinstance(cache, PlanningCache):
        cache = PlanningCache.open(cache, expected=cfg.data)
    elif cache.data_config != cfg.data:
        raise ValueError(f"cache {cache.root} was built with data settings "
                         f"{to_dict(cache.data_config)}, the config has {to_dict(cfg.data)}")
    if context.device.type == "cpu":
        keep_freed_memory()  # no page faults for the memory each step frees and takes again
    with deterministic(context.device.type == "cpu"):
        if cfg.uses_sparsedrive:
            from stabledrive.training.sparsedrive.loop import train_sparsedrive

            return train_sparsedrive(cfg, stage, cache, out_dir, Path(init) if init else None,
                                     split, context, resume, show_progress, log_samples,
                                     num_workers)
        if cfg.model.perception == Perception.CAMERA:
            # Imported here: the camera planner needs torchvision (the optional ``camera``
            # extra), the oracle planner does not.
            from stabledrive.training.camera_loop import train_camera

            return train_camera(cfg, stage, cache, out_dir, Path(init) if init else None, split,
                                context, resume, show_progress, log_samples, num_workers)
        return train_oracle(cfg, stage, cache, out_dir, Path(init) if init else None, split,
                            context, resume, show_progress, log_samples)

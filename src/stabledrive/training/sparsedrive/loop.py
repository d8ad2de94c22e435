"""The SparseDrive camera planner's training stages (``perception.architecture=sparsedrive``).

``stabledrive train --stage base|smm-init|smm|msts|momentum`` with a SparseDrive config
(`run.train` dispatches here) trains a `SparseDrivePlanner` end to end. The stages, their memory
kinds, schedule, checkpoint cadence, step log and resume rules are the other planners'
(`training.engine`, `training.run_state`); what is SparseDrive's:

- samples: the split's samples with all six images, scene-sequential rows
  (`perception.stream.CameraStream`: its sampler, image pipeline and DataLoader); the motion
  head's instance queue grows frame by frame, so rows that started at other frames cannot
  share a tensor: the cycle plays a step's rows one after another inside one forward (one DDP
  call) and the step's loss is the mean of the rows' losses (upstream normalises each term by
  the batch's matches instead);
- state: the row's planner memory and the heads' carried instances (`SparseDriveState`),
  detached after every step, both reset on a new segment;
- images: GridMask (``sparsedrive_train.grid_mask``, upstream's settings) drawn per step from
  the seed and the step;
- loss: upstream's terms (`sparsedrive.total_loss.sparsedrive_losses`: every detection and map
  layer, agent motion, planning classification / regression / status) on the GT of
  `data.sparsedrive_targets`; with the scaffold (msts) the planning terms read the refined plan
  of the GT command's branch and the scaffold's own terms are added
  (`losses.scaffold_terms`: phase, far, long), as the oracle stage's `losses.msts_loss` does;
- initialisation: ``base`` from an imported SparseDrive checkpoint (``ckpt import --from
  sparsedrive``, ``--init``) or from scratch with anchors fitted on the split
  (`sparsedrive.anchors.fit_sparsedrive_anchors`); the later stages from a SparseDrive planner
  checkpoint (every tensor it has, the memory fresh);
- optimiser: AdamW, the ResNet (``img_backbone.*``) at ``perception.backbone_lr_mult`` x the
  learning rate, the oracle's warm-up + cosine schedule.

Checkpoint: the common layout with "planner" = the `SparseDrivePlanner` state dict (upstream's
names plus ``memory.*``) and each rank's "data" = {"sampler", "memory", "sparsedrive"} (each
row's carried head instances as nested tensors). Resume is exact on CPU.
"""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Sequence

import numpy as np
import torch
from torch import Tensor, nn

from stabledrive.camera_types import CameraBatch
from stabledrive.checkpoint import Stage, load_checkpoint, restore_rng_state
from stabledrive.config import StableDriveConfig, to_dict
from stabledrive.data.cache import PlanningCache
from stabledrive.data.sampler import SceneSequentialSampler, scene_segments
from stabledrive.data.sparsedrive_targets import SparseDriveTargetBuilder, SparseDriveTargets
from stabledrive.models.sparsedrive.anchors import fit_sparsedrive_anchors
from stabledrive.models.sparsedrive.instance_bank import InstanceBankState
from stabledrive.models.sparsedrive.instance_queue import MotionQueueState
from stabledrive.models.sparsedrive.model import SparseDriveState
from stabledrive.models.sparsedrive.planner import (SparseDrivePlanner, SparseDrivePlanOutput,
                                                    play_rows)
from stabledrive.models.protocol import state_rows
from stabledrive.progress import progress_bar
from stabledrive.training.distributed import DistributedContext
from stabledrive.training.engine import (TrainResult, build_scheduler, finish_step,
                                         open_step_log, optimise, prepare_parameters)
from stabledrive.training.loop import load_initial_weights
from stabledrive.training.losses import Losses, add_scaffold_terms, scaffold_terms, winner_modes
from stabledrive.training.perception.loop import camera_indices, resolve_split
from stabledrive.training.perception.stream import CameraStream, map_target_builder
from stabledrive.training.run_state import (CHECKPOINT_NAME, PlannerRun, memory_tensors,
                                            restore_planner_run, save_run, split_record)
from stabledrive.training.scaffold import MotionStageScaffold, ScaffoldOutput

from stabledrive.training.sparsedrive.grid_mask import grid_mask
from stabledrive.training.sparsedrive.total_loss import sparsedrive_losses, total_loss
from stabledrive.training.step_log import Meter, StepLog
from stabledrive.types import MemoryState, Targets

__all__ = ["SCAFFOLD_TERMS", "sparsedrive_state_from", "sparsedrive_state_tensors",
           "train_sparsedrive"]

#: The scaffold's own logged terms (msts), beside upstream's.
SCAFFOLD_TERMS = ("phase", "far", "long")
_STATE_TYPES = {"det": InstanceBankState, "map": InstanceBankState, "motion": MotionQueueState}


def sparsedrive_state_tensors(state: SparseDriveState | None) -> dict[str, Any] | None:
    """The carried head instances as nested dicts of CPU tensors (a checkpoint's form)."""
    if state is None:
        return None
    record: dict[str, Any] = {}
    for name in _STATE_TYPES:
        part = getattr(state, name)
        record[name] = None if part is None else {
            f.name: (value.detach().cpu() if isinstance(value, Tensor) else value)
            for f in dataclasses.fields(part) for value in [getattr(part, f.name)]}
    return record


def detached(state: SparseDriveState) -> SparseDriveState:
    """``state`` with every tensor detached (the next step must not reach this step's graph)."""
    parts = {}
    for name in _STATE_TYPES:
        part = getattr(state, name)
        parts[name] = None if part is None else dataclasses.replace(part, **{
            f.name: value.detach() for f in dataclasses.fields(part)
            for value in [getattr(part, f.name)] if isinstance(value, Tensor)})
    return SparseDriveState(**parts)


def sparsedrive_state_from(record: dict[str, Any] | None,
                           device: torch.device) -> SparseDriveState | None:
    """The inverse of `sparsedrive_state_tensors`, on ``device``."""
    if record is None:
        return None
    parts = {name: None if record[name] is None else kind(**{
        key: value.to(device) if isinstance(value, Tensor) else value
        for key, value in record[name].items()}) for name, kind in _STATE_TYPES.items()}
    return SparseDriveState(**parts)


class _SparseDriveCycle(nn.Module):
    """The planner and (msts) the scaffold as one module: one forward over a step's rows, one
    DDP call. Returns per row: the output, the heads' new state and the scaffold's refinement
    (None without it); and the rows' new memory."""

    def __init__(self, model: SparseDrivePlanner, scaffold: MotionStageScaffold | None) -> None:
        super().__init__()
        self.model = model
        self.scaffold = scaffold

    def forward(self, camera: CameraBatch, command: Tensor,
                states: tuple[SparseDriveState | None, ...], memory: MemoryState
                ) -> tuple[list[SparseDrivePlanOutput], tuple[SparseDriveState, ...],
                           MemoryState, list[ScaffoldOutput | None]]:
        outputs, carried, new_memory = play_rows(self.model, camera, command, states, memory)
        refined: list[ScaffoldOutput | None] = []
        for row, output in enumerate(outputs):
            plan = output.plan
            refined.append(None if self.scaffold is None else self.scaffold(
                plan.queries, plan.increments, plan.previous_queries, plan.history_valid,
                command=command[row:row + 1]))
        return outputs, carried, new_memory, refined


@dataclass
class _SparseDriveRun(PlannerRun):
    """`run_state.PlannerRun` plus each row's carried head instances, the (DDP-wrapped) cycle
    and the sampler position of the last finished step."""

    states: tuple[SparseDriveState | None, ...]
    cycle: nn.Module
    sampler_state: dict[str, Any]

    def rank_state(self) -> dict[str, Any]:
        return {"sampler": self.sampler_state, "memory": memory_tensors(self.memory),
                "sparsedrive": [sparsedrive_state_tensors(s) for s in self.states]}


def build_sparsedrive_optimizer(model: nn.Module, lr: float, backbone_lr_mult: float,
                                weight_decay: float, betas: tuple[float, float]
                                ) -> torch.optim.AdamW:
    """AdamW: ``img_backbone.*`` at ``backbone_lr_mult`` x ``lr``; weight decay on matrices
    and kernels only (not on biases, norms, anchors or the SSM's A_log / D)."""
    groups = []
    for backbone in (True, False):
        named = [(n, p) for n, p in model.named_parameters()
                 if p.requires_grad and n.startswith("model.img_backbone.") == backbone]
        exempt = [p for n, p in named if p.dim() < 2 or n.endswith(".anchor")
                  or getattr(p, "_no_weight_decay", False)]
        exempt_ids = {id(p) for p in exempt}
        decay = [p for _, p in named if id(p) not in exempt_ids]
        rate = lr * (backbone_lr_mult if backbone else 1.0)
        groups += [{"params": decay, "lr": rate, "weight_decay": weight_decay},
                   {"params": exempt, "lr": rate, "weight_decay": 0.0}]
    return torch.optim.AdamW([g for g in groups if g["params"]], lr=lr, betas=betas)


def _initialise(model: SparseDrivePlanner, cfg: StableDriveConfig, stage: Stage,
                init: Path | None, checkpoint: dict[str, Any] | None, cache: PlanningCache,
                indices: np.ndarray) -> dict[str, Any]:
    """Weights of a fresh run (module docstring) from ``checkpoint`` (the file ``init``, read),
    or anchors fitted on ``indices`` without one; returns the run record's entry."""
    if init is None or checkpoint is None:
        return {"anchors": fit_sparsedrive_anchors(model, cache, indices, cfg.train.seed)}
    theirs = checkpoint.get("config", {}).get("sparsedrive")
    if theirs is not None and theirs != to_dict(cfg.sparsedrive):
        raise ValueError(f"--init {init}: its SparseDrive config differs from this run's "
                         "(the sparsedrive section); import it with the variant of this run")
    if "model" not in checkpoint.get("config", {}):  # an imported upstream checkpoint
        if stage != Stage.BASE:
            raise ValueError(f"--init {init}: an imported SparseDrive checkpoint starts the "
                             f"'base' stage; {stage.value!r} starts from a planner checkpoint")
        target = model.state_dict()
        weights = checkpoint["planner"]
        unknown = sorted(set(weights) - set(target))
        if unknown:
            raise ValueError(f"--init {init}: {len(unknown)} tensors unknown to this planner "
                             f"{unknown[:8]}")
        model.load_state_dict({**target, **weights}, strict=True)
        return {"path": str(init), "loaded": len(weights),
                "fresh": sorted(set(target) - set(weights))}
    return {"path": str(init), **load_initial_weights(model, checkpoint, cfg.model, str(init))}


def _build_run(cfg: StableDriveConfig, stage: Stage, cache: PlanningCache,
               split: str | Sequence[str], init: Path | None, context: DistributedContext,
               resumed: bool) -> _SparseDriveRun:
    rows = cfg.train.rows_per_rank(context.world_size)
    indices = camera_indices(cache, resolve_split(cache, split))
    segments = scene_segments(cache.arrays["scene_name"][indices], indices,
                              cfg.train.segments_per_scene)
    sampler = SceneSequentialSampler(segments, rows, rank=context.rank,
                                     world_size=context.world_size, seed=cfg.train.seed)
    torch.manual_seed(cfg.train.seed)  # the same initial weights on every rank
    model = SparseDrivePlanner(cfg.sparsedrive, cfg.model)
    extra: dict[str, Any] = {"stage": stage.value, "split": split_record(split),
                             "world_size": context.world_size, "batch_size_per_rank": rows,
                             "num_samples": len(indices)}
    checkpoint = load_checkpoint(init) if init is not None and not resumed else None
    if not resumed:
        extra["init"] = _initialise(model, cfg, stage, init, checkpoint, cache, indices)
    scaffold = (MotionStageScaffold(cfg.scaffold, cfg.model.horizon_steps)
                if stage == Stage.MSTS else None)
    if scaffold is not None and checkpoint is not None and checkpoint.get("scaffold"):
        scaffold.load_state_dict(checkpoint["scaffold"], strict=True)
    modules: list[nn.Module] = [model] + ([scaffold] if scaffold is not None else [])
    for module in modules:
        module.to(context.device)
    cycle: nn.Module = _SparseDriveCycle(model, scaffold)
    optimizer = build_sparsedrive_optimizer(cycle, cfg.optim.lr, cfg.perception.backbone_lr_mult,
                                            cfg.optim.weight_decay,
                                            (cfg.optim.betas[0], cfg.optim.betas[1]))
    scheduler = build_scheduler(optimizer, cfg.train.steps, cfg.optim)
    if context.is_distributed:
        cycle = nn.parallel.DistributedDataParallel(cycle, find_unused_parameters=True)
    return _SparseDriveRun(model, scaffold, optimizer, scheduler, sampler,
                           model.initial_memory(rows, context.device), extra,
                           states=(None,) * rows, cycle=cycle,
                           sampler_state=sampler.state_dict())


def sparsedrive_step_losses(output: SparseDrivePlanOutput, refined: ScaffoldOutput | None,
                            targets: Sequence[SparseDriveTargets], plan_targets: Targets,
                            cfg: StableDriveConfig, context: DistributedContext | None = None
                            ) -> Losses:
    """Upstream's loss terms of one cycle, the planning ones on the refined plan with the
    scaffold, plus the scaffold's own terms (module docstring)."""
    result = output.sparsedrive
    if refined is not None:
        plan = output.plan
        B, C, K, T, _ = plan.increments.shape
        branch = plan_targets.command.argmax(dim=-1)  # (B,)
        chosen = torch.nn.functional.one_hot(branch, C).bool()[:, :, None, None, None]
        increments = torch.where(chosen, refined.increments, plan.increments)  # (B,C,K,T,2)
        motion = result.motion
        assert motion is not None
        motion = dataclasses.replace(motion, plan_increments=motion.plan_increments[:-1] + (
            increments.reshape(B, 1, C * K, T, 2),))
        result = dataclasses.replace(result, motion=motion)
    terms = sparsedrive_losses(result, targets, cfg.sparsedrive_train.loss)
    total = total_loss(terms)
    terms["base"] = total.detach()  # L_base (the training-dynamics figure's left panel)
    if refined is not None:
        positions = refined.positions[:, 0]  # (B, K, T, 2) the GT command's branch
        winner = winner_modes(positions, plan_targets.ego_future_xy,
                              plan_targets.ego_future_mask)
        extra = scaffold_terms(refined.increments, refined.phase_logits.float(), winner,
                               plan_targets, cfg.loss, context)
        total = add_scaffold_terms(total, extra, cfg.loss)
        terms = {**terms, **{name: extra[name] for name in SCAFFOLD_TERMS}}
    return Losses(total=total, terms=terms)


def mean_losses(rows: Sequence[Losses]) -> Losses:
    """The mean of the rows' losses, term by term (every row has the same terms)."""
    count = len(rows)
    return Losses(total=torch.stack([row.total for row in rows]).sum() / count,
                  terms={name: torch.stack([row.terms[name] for row in rows]).sum() / count
                         for name in rows[0].terms})


def train_sparsedrive(cfg: StableDriveConfig, stage: Stage, cache: PlanningCache, out_dir: Path,
                      init: Path | None, split: str | Sequence[str],
                      context: DistributedContext, resume: dict[str, Any] | None,
                      show_progress: bool, log_samples: bool, num_workers: int = 0
                      ) -> TrainResult:
    """Train one SparseDrive planner stage (module docstring); called by `run.train`, which
    checked the stage, the config and the resume checkpoint."""
    checkpoint_path = out_dir / CHECKPOINT_NAME
    run = _build_run(cfg, stage, cache, split, init, context, resume is not None)
    start = int(resume["step"]) if resume is not None else 0
    if resume is not None:
        restore_planner_run(run, resume, context)
        data = resume["scheduler"]["data"][context.rank]
        run.states = tuple(sparsedrive_state_from(record, context.device)
                           for record in data["sparsedrive"])
        run.sampler_state = data["sampler"]
    stream = CameraStream(cache, run.sampler, cfg.perception.images, cfg.train.seed, start,
                          map_target_builder(cache, cfg.perception.map), context.device,
                          num_workers)
    if resume is not None:  # the stream's DataLoader drew a seed: the saved RNG again
        restore_rng_state(resume["rng"]["ranks"][context.rank])
    motion = cfg.sparsedrive.motion
    builder = SparseDriveTargetBuilder(cache, cache.manifest["dataroot"],
                                       ego_steps=motion.ego_steps,
                                       agent_steps=motion.agent_steps)
    meter = Meter()
    log: StepLog | None = None
    try:
        meter, log = _loop(run, cfg, stage, cache, stream, builder, start, checkpoint_path,
                           context, out_dir, show_progress, log_samples, resume is not None)
    finally:
        if log is not None:
            log.close()
    return TrainResult.of_run(out_dir, cfg.train.steps, start, resume is not None, meter)


def _loop(run: _SparseDriveRun, cfg: StableDriveConfig, stage: Stage, cache: PlanningCache,
          stream: CameraStream, builder: SparseDriveTargetBuilder, start: int,
          checkpoint_path: Path, context: DistributedContext, out_dir: Path,
          show_progress: bool, log_samples: bool, resumed: bool
          ) -> tuple[Meter, StepLog | None]:
    device = context.device
    parameters = prepare_parameters(run)
    meter = Meter()
    log: StepLog | None = None
    targets_of: dict[int, SparseDriveTargets] = {}
    ddp = isinstance(run.cycle, nn.parallel.DistributedDataParallel)
    A, P = cfg.model.max_agents, cfg.model.max_polylines
    progress = progress_bar(context.is_main and show_progress, total=cfg.train.steps,
                            initial=start, desc=f"train {stage.value} (sparsedrive)",
                            unit="step", dynamic_ncols=True)
    with progress:
        for step in range(start + 1, cfg.train.steps + 1):
            began = time.perf_counter()
            rows = next(stream)
            batch, plan_targets = cache.batch(rows.indices, A, P, reset=rows.reset)
            plan_targets = plan_targets.to(device)
            for index in rows.indices:
                if int(index) not in targets_of:
                    targets_of[int(index)] = builder.sample(int(index)).to(device)
            targets = [targets_of[int(index)] for index in rows.indices]
            cameras = rows.cameras
            if cfg.sparsedrive_train.grid_mask.enabled:
                draw = torch.Generator().manual_seed(cfg.train.seed * 1_000_003 + step)
                cameras = dataclasses.replace(cameras, images=grid_mask(
                    cameras.images, cfg.sparsedrive_train.grid_mask, draw))
            states = tuple(None if reset else state
                           for reset, state in zip(rows.reset.tolist(), run.states))
            outputs, new_states, memory, refined = run.cycle(cameras, plan_targets.command,
                                                             states, run.memory)
            losses = mean_losses([
                sparsedrive_step_losses(output, refinement, [targets[row]],
                                        state_rows(plan_targets, torch.tensor([row])), cfg,
                                        context)
                for row, (output, refinement) in enumerate(zip(outputs, refined))])
            names = tuple(losses.terms)
            if log is None:
                columns = ["step", "lr", "loss", *names, "grad_norm", "history_valid",
                           "samples_per_s"]
                log = open_step_log(out_dir, cfg, columns, start if resumed else None,
                                    log_samples, context)
            tokens = list(batch.sample_tokens)
            grad_norm, lr = optimise(run, losses, parameters, cfg, step, tokens, context,
                                     average=not ddp)
            run.memory = memory.detach()
            run.states = tuple(detached(state) for state in new_states)
            run.sampler_state = rows.sampler_state
            valid = torch.cat([output.plan.history_valid for output in outputs]).detach()
            finish_step(run, cfg, stage, step, names, losses, {"history_valid": valid},
                        valid, tokens, rows.reset, grad_norm, lr, began, checkpoint_path,
                        context, log, progress, log_samples, meter)
    if cfg.train.steps == 0 and not resumed:  # e.g. smm-init with 0 steps: the initial weights
        save_run(run, cfg, stage, 0, checkpoint_path, context)
    return meter, log


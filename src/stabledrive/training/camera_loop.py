"""The camera planner's training stages: images in, perception and planning losses together.

``stabledrive train --stage base|smm-init|smm|msts|momentum --set model.perception=camera``
(`run.train` dispatches here) trains a `CameraPlanner` end to end. The stages, their memory
kinds, the schedule, the checkpoint cadence, the log and the resume rules are the oracle
stages' (`training.loop`; the run state, optimiser step, log and checkpoint are the engine's,
`training.engine`); what differs:

- samples: the split's samples with all six camera images (`perception.loop.camera_indices`);
  scene-sequential rows as for the oracle planner, each rank its own segments;
- state: each row carries the planner's ``MemoryState`` *and* the front end's ``CameraState``
  (detector and map instances) from its previous frame, both detached after every step; the
  models reset both on a new scene, a time step outside (0, ``data.max_continuity_gap_s``] or
  the reset flag of a row that starts a segment;
- loss: the oracle stage's planning loss (`losses.base_loss`, or `losses.msts_loss` with the
  scaffold) on the GT-command branch, plus the perception losses with their own weights
  (`perception.loop.perception_losses`: detection + map, every decoder layer). The planner's
  agents are the top detections, so their motion targets come from the detector's Hungarian
  assignment (`detected_agent_targets`): a detection matched to a GT box takes that agent's GT
  future *displacements* (from the GT box's current centre, as SparseDrive's motion targets),
  added to the detection's centre, and its future mask; an unmatched detection gets no motion
  loss;
- initialisation: ``base`` from scratch (k-means plan anchors on the split's trajectories, box
  and map anchors on its samples with images) or from a perception checkpoint (``--init``:
  backbone, detector and map head loaded by name, `models.loading.load_perception_weights`);
  the later stages from a camera planner checkpoint (`loop.load_initial_weights`: every
  tensor it has, the new memory fresh);
- optimiser: AdamW with the ResNet at ``perception.backbone_lr_mult`` x the learning rate
  (`perception.loop.build_perception_optimizer`), the oracle's warm-up + cosine schedule;
- mixed precision: ``train.amp`` = bf16 or fp16 runs the forward pass under
  ``torch.autocast`` (fp16 on CUDA only, with a ``GradScaler``); losses in float32
  (`training.precision`, shared with the perception stage);
- torchrun: the planner (and the scaffold) in one ``DistributedDataParallel`` module, so
  gradient all-reduce overlaps the backward pass; each rank keeps its own memory and
  perception state.

Checkpoint: the oracle layout with "planner" = the `CameraPlanner` state dict (``backbone.*``,
``detector.*``, ``map_head.*``, ``ego_instance.*``, ``planner.*``), and each rank's "data" =
{"sampler", "memory", "state" (detector instances), "map_state" (map instances)}. Resume is
exact on CPU (model, optimiser, schedule, sampler, both states, RNG).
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

from stabledrive.checkpoint import Stage, file_sha256, load_checkpoint, restore_rng_state
from stabledrive.config import Perception, StableDriveConfig, to_dict
from stabledrive.data.cache import PlanningCache
from stabledrive.data.camera_dataset import detection_rows
from stabledrive.data.sampler import SceneSequentialSampler, scene_segments
from stabledrive.models.anchors import training_anchors as plan_anchors
from stabledrive.models.camera_planner import CameraPlanner, CameraPlanOutput
from stabledrive.models.loading import (camera_state_from, camera_state_tensors,
                                        front_end_tensors, load_perception_weights)
from stabledrive.models.perception.camera_encoder import CameraScene
from stabledrive.models.perception.front_end import CameraState
from stabledrive.progress import progress_bar
from stabledrive.training.distributed import DistributedContext
from stabledrive.training.engine import (TrainResult, build_scheduler, finish_step,
                                         open_step_log, optimise, prepare_parameters)
from stabledrive.training.loop import BASE_TERMS, MSTS_TERMS, load_initial_weights
from stabledrive.training.losses import Losses, base_loss, msts_loss
from stabledrive.training.perception.loop import (MAP_TERMS, build_perception_optimizer,
                                                  camera_indices, detection_training_anchors,
                                                  perception_losses,
                                                  resolve_split, training_map_anchors)
from stabledrive.training.perception.losses import DETECTION_TERMS
from stabledrive.training.perception.matcher import HungarianMatcher, Match
from stabledrive.training.perception.stream import CameraStep, CameraStream, map_target_builder
from stabledrive.training.precision import autocast, grad_scaler, in_float32
from stabledrive.training.run_state import (CHECKPOINT_NAME, PlannerRun, config_differences,
                                            memory_tensors, restore_planner_run, save_run,
                                            split_record)
from stabledrive.training.step_log import Meter, StepLog
from stabledrive.training.scaffold import MotionStageScaffold, ScaffoldOutput
from stabledrive.types import Targets

__all__ = ["ARCHITECTURE_SECTIONS", "DetectionFutures", "detected_agent_targets",
           "detection_futures", "train_camera"]

#: Perception config sections that decide the front end's tensors: an initialisation
#: checkpoint must agree with this run in them.
ARCHITECTURE_SECTIONS = ("backbone", "d_model", "detector", "map")


# ---------------------------------------------------------------------------------------------
# Motion targets of the detected agents
# ---------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class DetectionFutures:
    """The GT futures of a batch's detection targets, aligned with ``DetectionTargets``.

    Attributes:
        future_xy: (B, G, T, 2) float32 future centres [m], current lidar frame.
        future_mask: (B, G, T) bool the future step exists.
        current_xy: (B, G, 2) float32 current centres [m].
    """

    future_xy: Tensor
    future_mask: Tensor
    current_xy: Tensor


def detection_futures(cache: PlanningCache, indices: Sequence[int] | np.ndarray, num_boxes: int,
                      device: torch.device | str = "cpu") -> DetectionFutures:
    """`DetectionFutures` of the given samples, G = ``num_boxes`` (the batch's padded G)."""
    a = cache.arrays
    rows = detection_rows(cache, [int(i) for i in indices])
    T = cache.data_config.horizon_steps
    future_xy = np.zeros((len(rows), num_boxes, T, 2), np.float32)
    future_mask = np.zeros((len(rows), num_boxes, T), bool)
    current_xy = np.zeros((len(rows), num_boxes, 2), np.float32)
    for b, r in enumerate(rows):
        future_xy[b, :len(r)] = a["agent_future_xy"][r]
        future_mask[b, :len(r)] = a["agent_future_mask"][r]
        current_xy[b, :len(r)] = a["agent_xy"][r]
    return DetectionFutures(*(torch.from_numpy(x).to(device)
                              for x in (future_xy, future_mask, current_xy)))


def detected_agent_targets(targets: Targets, scene: CameraScene, matches: Sequence[Match],
                           futures: DetectionFutures, num_instances: int) -> Targets:
    """``targets`` with the agent futures of the planner's agents (the top detections).

    Agent a of row b came from detection instance ``scene.agent_index[b, a]``; if the
    detector's assignment ``matches[b]`` matched that instance to GT box g, the agent's target
    is its detected centre plus g's GT future displacements, and g's future mask; otherwise
    (or on padding) the mask is all False: no motion loss.

    Args:
        targets: the rows' GT (ego futures and command kept).
        scene: the camera encoder's output (agent_index, the perceived agents).
        matches: the detector's last-layer assignment per row.
        futures: the rows' `DetectionFutures`.
        num_instances: Q, the detector's instances per row.
    """
    agents = scene.batch
    B, A = agents.agent_mask.shape
    T = targets.ego_future_xy.shape[1]
    device = agents.agent_xy.device
    future_xy = torch.zeros(B, A, T, 2, device=device)
    future_mask = torch.zeros(B, A, T, dtype=torch.bool, device=device)
    for b, match in enumerate(matches):
        gt_of_instance = torch.full((num_instances,), -1, dtype=torch.int64, device=device)
        gt_of_instance[match.instances.to(device)] = match.targets.to(device)
        gt = gt_of_instance[scene.agent_index[b]]  # (A,)
        hit = (gt >= 0) & agents.agent_mask[b]
        g = gt[hit]
        displacement = futures.future_xy[b, g] - futures.current_xy[b, g, None]  # (H, T, 2)
        future_xy[b, hit] = agents.agent_xy[b, hit, None].float() + displacement
        future_mask[b, hit] = futures.future_mask[b, g]
    return dataclasses.replace(targets, agent_future_xy=future_xy, agent_future_mask=future_mask)


# ---------------------------------------------------------------------------------------------
# The run
# ---------------------------------------------------------------------------------------------


class _CameraCycle(nn.Module):
    """The camera planner and (msts) the scaffold as one module: one forward, one DDP."""

    def __init__(self, model: CameraPlanner, scaffold: MotionStageScaffold | None) -> None:
        super().__init__()
        self.model = model
        self.scaffold = scaffold

    def forward(self, *inputs: Any) -> tuple[CameraPlanOutput, Any, CameraState,
                                             ScaffoldOutput | None]:
        output, memory, state = self.model(*inputs)
        refined = None
        if self.scaffold is not None:
            plan = output.plan
            refined = self.scaffold(plan.queries, plan.increments, plan.previous_queries,
                                    plan.history_valid)
        return output, memory, state, refined


@dataclass
class _CameraRun(PlannerRun):
    """`run_state.PlannerRun` plus the perception state, the (DDP-wrapped) cycle and the sampler
    position of the last finished step (DataLoader workers draw ahead of it)."""

    state: CameraState
    cycle: nn.Module
    sampler_state: dict[str, Any]

    def rank_state(self) -> dict[str, Any]:
        return {"sampler": self.sampler_state, "memory": memory_tensors(self.memory),
                **camera_state_tensors(self.state)}


def _init_record(init: Path, checkpoint: dict[str, Any], record: dict[str, Any]
                 ) -> dict[str, Any]:
    return {"path": str(init.resolve()), "sha256": file_sha256(init),
            "stage": checkpoint["stage"], "step": checkpoint["step"], **record}


def _check_init(cfg: StableDriveConfig, stage: Stage, init: Path,
                checkpoint: dict[str, Any]) -> None:
    """A clear error for an initialisation checkpoint this camera stage cannot start from."""
    source = checkpoint["stage"]
    if source == Stage.PERCEPTION.value and stage != Stage.BASE:
        raise ValueError(f"--init {init}: a perception checkpoint starts the camera 'base' "
                         f"stage; {stage.value!r} starts from a camera planner checkpoint")
    model = checkpoint["config"].get("model", {})
    if source != Stage.PERCEPTION.value and model.get("perception") != Perception.CAMERA.value:
        raise ValueError(f"--init {init}: an oracle planner checkpoint (model.perception="
                         f"{model.get('perception', 'oracle')!r}) cannot start a camera planner")
    theirs = {k: v for k, v in checkpoint["config"].get("perception", {}).items()
              if k in ARCHITECTURE_SECTIONS}
    mine = {k: v for k, v in to_dict(cfg.perception).items() if k in ARCHITECTURE_SECTIONS}
    differences = config_differences({"perception": mine}, {"perception": theirs})
    if differences:
        raise ValueError(f"--init {init}: its camera front end differs from this run's in "
                         f"{len(differences)} fields: {differences[:8]}")


def _build_camera_run(cfg: StableDriveConfig, stage: Stage, cache: PlanningCache,
                      split: str | Sequence[str], init: Path | None,
                      resume: dict[str, Any] | None, context: DistributedContext
                      ) -> tuple[_CameraRun, np.ndarray]:
    indices = camera_indices(cache, resolve_split(cache, split))
    segments = scene_segments(cache.arrays["scene_name"][indices], indices,
                              cfg.train.segments_per_scene)
    rows = cfg.train.rows_per_rank(context.world_size)
    sampler = SceneSequentialSampler(segments, rows, rank=context.rank,
                                     world_size=context.world_size, seed=cfg.train.seed)
    torch.manual_seed(cfg.train.seed)  # the same initial weights on every rank
    model_cfg, perception = cfg.model, cfg.perception
    extra: dict[str, Any] = {"stage": stage.value, "split": split_record(split),
                             "world_size": context.world_size, "batch_size_per_rank": rows,
                             "num_samples": len(indices)}
    init_checkpoint = load_checkpoint(init) if resume is None and init is not None else None
    if init is not None and init_checkpoint is not None:
        _check_init(cfg, stage, init, init_checkpoint)
    source = resume if resume is not None else init_checkpoint
    tensors = front_end_tensors(source) if source is not None else {}
    if source is not None and source["stage"] != Stage.PERCEPTION.value:
        anchors = source["planner"]["planner.anchors"]
    else:
        # The plan anchors need trajectories, not images: every sample of the split.
        every = cache.split_indices(resolve_split(cache, split))
        anchors = plan_anchors(cache, every, model_cfg.num_modes, cfg.train.seed,
                               model_cfg.num_commands)
        extra["anchors"] = f"k-means on {split} (seed {cfg.train.seed})"
    detection = tensors.get("detector.bank.anchors")
    if detection is None:
        detection = detection_training_anchors(cache, indices, perception.detector.num_anchors,
                                               cfg.train.seed)
        extra["box_anchors"] = f"k-means of the GT boxes of {len(indices)} samples of {split}"
    polylines = tensors.get("map_head.anchors")
    if polylines is None:
        polylines = training_map_anchors(map_target_builder(cache, perception.map), indices,
                                         perception.map.num_instances, cfg.train.seed)
        extra["map_anchors"] = f"k-means of the map GT of {len(indices)} samples of {split}"
    model = CameraPlanner(model_cfg, perception, anchors, detection, polylines,
                          max_gap_s=cfg.data.max_continuity_gap_s,
                          load_backbone_weights=source is None)
    scaffold = (MotionStageScaffold(cfg.scaffold, model_cfg.horizon_steps)
                if stage == Stage.MSTS else None)
    if init is not None and init_checkpoint is not None:
        if init_checkpoint["stage"] == Stage.PERCEPTION.value:
            loaded = load_perception_weights(model, init_checkpoint)
            fresh = sorted(set(model.state_dict()) - set(front_end_tensors(init_checkpoint)))
            record: dict[str, Any] = {"loaded": loaded, "fresh": fresh}
        else:
            record = load_initial_weights(model, init_checkpoint, model_cfg, str(init))
            if scaffold is not None and init_checkpoint.get("scaffold"):
                scaffold.load_state_dict(init_checkpoint["scaffold"], strict=True)
                record["scaffold"] = "loaded"
        extra["init"] = _init_record(init, init_checkpoint, record)
    model.to(context.device)
    modules: list[nn.Module] = [model] + ([scaffold] if scaffold is not None else [])
    for module in modules:
        module.to(context.device)
    optimizer = build_perception_optimizer(nn.ModuleList(modules), perception, cfg.optim.lr,
                                           cfg.optim.weight_decay,
                                           (cfg.optim.betas[0], cfg.optim.betas[1]))
    scheduler = build_scheduler(optimizer, cfg.train.steps, cfg.optim)
    cycle: nn.Module = _CameraCycle(model, scaffold)
    if context.is_distributed:
        # Every parameter takes part in every forward (masked rows give zero gradients), so
        # DDP needs no unused-parameter search; it broadcasts rank 0's weights here.
        cycle = nn.parallel.DistributedDataParallel(cycle)
    run = _CameraRun(model, scaffold, optimizer, scheduler, sampler,
                     model.initial_memory(rows, context.device), extra,
                     state=model.initial_state(rows, context.device), cycle=cycle,
                     sampler_state=sampler.state_dict())
    return run, indices


def _restore_camera(run: _CameraRun, checkpoint: dict[str, Any],
                    context: DistributedContext) -> None:
    """`run_state.restore_planner_run` (weights, optimiser, schedule, sampler, memory, RNG) plus
    the perception state."""
    restore_planner_run(run, checkpoint, context)
    data = checkpoint["scheduler"]["data"][context.rank]
    run.state = camera_state_from(data, context.device)
    run.sampler_state = data["sampler"]


def camera_losses(output: CameraPlanOutput, refined: ScaffoldOutput | None, targets: Targets,
                  rows: CameraStep, futures: DetectionFutures, matcher: HungarianMatcher,
                  cfg: StableDriveConfig, context: DistributedContext | None = None) -> Losses:
    """Planning loss (base, or MSTS with ``refined``) + perception losses of one cycle.

    Under several ranks (``context``) the planning terms are normalised by the global batch's
    counts (`losses.base_loss`), and so are the perception terms (`perception_losses`).

    Returns:
        ``Losses`` whose terms are the planning terms, ``DETECTION_TERMS`` and ``MAP_TERMS``.
    """
    perception = perception_losses(output.detections, output.map, rows, matcher,
                                   cfg.perception, context=context)
    motion = detected_agent_targets(targets, output.scene, perception.matches, futures,
                                    output.detections.final.boxes.shape[1])
    plan, agents = in_float32(output.plan), output.scene.batch
    if refined is not None:
        planning = msts_loss(plan, refined.increments.float(), refined.phase_logits.float(),
                             motion, agents.agent_xy, agents.agent_mask, cfg.loss, context)
    else:
        planning = base_loss(plan, motion, agents.agent_xy, agents.agent_mask, cfg.loss,
                             context)
    return Losses(total=planning.total + perception.total,
                  terms={**planning.terms, **perception.terms})


def train_camera(cfg: StableDriveConfig, stage: Stage, cache: PlanningCache, out_dir: Path,
                 init: Path | None, split: str | Sequence[str], context: DistributedContext,
                 resume: dict[str, Any] | None, show_progress: bool, log_samples: bool,
                 num_workers: int = 0) -> TrainResult:
    """Train one camera planner stage (module docstring); called by `run.train`, which
    checked the stage, the config and the resume checkpoint."""
    checkpoint_path = out_dir / CHECKPOINT_NAME
    run, _ = _build_camera_run(cfg, stage, cache, split, init, resume, context)
    start = int(resume["step"]) if resume is not None else 0
    if resume is not None:  # before the stream: DataLoader workers start drawing at once
        _restore_camera(run, resume, context)
    stream = CameraStream(cache, run.sampler, cfg.perception.images, cfg.train.seed, start,
                          map_target_builder(cache, cfg.perception.map), context.device,
                          num_workers)
    if resume is not None:  # the stream's DataLoader drew a seed: the saved RNG again
        restore_rng_state(resume["rng"]["ranks"][context.rank])
    planning = MSTS_TERMS if stage == Stage.MSTS else BASE_TERMS
    names = planning + DETECTION_TERMS + MAP_TERMS
    flags = ("history_valid", "temporal_valid")
    columns = ["step", "lr", "loss", *names, "grad_norm", *flags, "samples_per_s"]
    log = open_step_log(out_dir, cfg, columns, start if resume is not None else None,
                        log_samples, context)
    try:
        meter = _camera_loop(run, cfg, stage, cache, stream, names, start, checkpoint_path,
                             context, log, show_progress, log_samples, resume is not None)
    finally:
        if log is not None:
            log.close()
    return TrainResult.of_run(out_dir, cfg.train.steps, start, resume is not None, meter)


def _camera_loop(run: _CameraRun, cfg: StableDriveConfig, stage: Stage, cache: PlanningCache,
                 stream: CameraStream, names: tuple[str, ...], start: int,
                 checkpoint_path: Path, context: DistributedContext, log: StepLog | None,
                 show_progress: bool, log_samples: bool, resumed: bool) -> Meter:
    device, amp = context.device, cfg.train.amp
    parameters = prepare_parameters(run)
    meter = Meter()
    matcher = HungarianMatcher(cfg.perception.loss)
    scaler = grad_scaler(amp, device)
    ddp = isinstance(run.cycle, nn.parallel.DistributedDataParallel)
    A, P = cfg.model.max_agents, cfg.model.max_polylines
    progress = progress_bar(context.is_main and show_progress, total=cfg.train.steps,
                            initial=start, desc=f"train {stage.value} (camera)", unit="step",
                            dynamic_ncols=True)
    with progress:
        for step in range(start + 1, cfg.train.steps + 1):
            began = time.perf_counter()
            rows = next(stream)
            batch, targets = cache.batch(rows.indices, A, P, reset=rows.reset)
            batch, targets = batch.to(device), targets.to(device)
            futures = detection_futures(cache, rows.indices, rows.detection.mask.shape[1],
                                        device)
            with autocast(amp, device):
                output, memory, state, refined = run.cycle(batch, rows.cameras, run.state,
                                                           run.memory, targets.command)
            losses = camera_losses(output, refined, targets, rows, futures, matcher, cfg,
                                   context)
            tokens = list(batch.sample_tokens)
            grad_norm, lr = optimise(run, losses, parameters, cfg, step, tokens, context,
                                     average=not ddp, scaler=scaler)
            run.memory, run.state, run.sampler_state = memory.detach(), state, rows.sampler_state
            valid = output.plan.history_valid.detach()
            finish_step(run, cfg, stage, step, names, losses,
                        {"history_valid": valid,
                         "temporal_valid": output.detections.temporal_valid},
                        valid, tokens, rows.reset, grad_norm, lr, began, checkpoint_path,
                        context, log, progress, log_samples, meter)
    if cfg.train.steps == 0 and not resumed:  # smm-init with 0 steps
        save_run(run, cfg, stage, 0, checkpoint_path, context)
    return meter

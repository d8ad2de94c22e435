"""The perception stage: ``stabledrive train --stage perception`` trains the camera detector and
the online map head together (the camera front end, `front_end.CameraPerception`).

What a run does:

- samples: the split's samples that have all six camera images (the bundled data: the 41
  keyframes of scene-0916 and scene-0061 k0);
- anchors: k-means of those samples' GT boxes (`instance_bank.kmeans_anchors`, seed
  ``train.seed``), stored in the checkpoint as the parameter ``detector.bank.anchors``; the map
  head's: k-means of their map GT polylines (`map_head.kmeans_map_anchors`), the parameter
  ``map_head.anchors``;
- map GT: the scene's ``MapSource`` polylines (`map_expansion.map_source_for_cache`: the map
  expansion when present, else the bundled lanes) in each sample's lidar frame, clipped to the
  head's ROI (`data.map_targets.MapTargetBuilder`), computed once per sample;
- batches: scene-sequential rows (`data.sampler.SceneSequentialSampler`, as for the planner), so
  each row's carried instances (`CameraState`: the detector's and the map head's, detached
  between steps) come from its real previous frame; the step where a row starts a new segment
  resets both. `stream.CameraStream` decodes and augments the JPEGs in DataLoader workers
  (augmentation draw = the step number, so a run is reproducible);
- loss: `perception_losses` = `losses.detection_loss` + `map_losses.map_loss`, each over every
  decoder layer of its head and with its own weights (``perception.loss``,
  ``perception.map_loss``); AdamW with the ResNet at ``perception.backbone_lr_mult`` times the
  learning rate (`build_perception_optimizer`), the planner's linear warm-up + cosine schedule
  (``optim``), gradient clipping;
- mixed precision: ``train.amp`` = bf16 (CPU or CUDA) or fp16 (CUDA, with a ``GradScaler``)
  runs the forward pass under ``torch.autocast``; matching and losses in float32
  (`training.precision`, as the camera planner stages);
- torchrun: ``torchrun --nproc_per_node N -m stabledrive train --stage perception ...``
  trains the front end in ``DistributedDataParallel`` (gloo on CPU, nccl on CUDA; gradient
  all-reduce overlaps the backward pass). Each rank draws its own scene segments and keeps
  its own carried instances (never reduced); losses are logged as their mean over ranks;
  rank 0 writes the directory.

Output directory:

    DIR/config.json      the resolved config
    DIR/checkpoint.pt    every ``train.checkpoint_every`` steps and at the end (atomic); an
                         existing one of the same config, split and number of ranks is resumed
                         (model, optimiser, schedule, each rank's sampler position, carried
                         instances and RNG: exact on CPU)
    DIR/train_log.csv    step, lr, loss, the four unweighted detection terms, the two map terms
                         (map_classification, map_points), grad_norm, temporal_valid (fraction
                         of rows that used carried instances), samples_per_s (all ranks)
    DIR/train_samples.csv with ``log_samples``: step, rank, row, sample_token, reset and
                         history_valid (the row used carried instances) of every row

Checkpoint (`stabledrive.checkpoint` format, stage ``perception``): "planner" holds the
`CameraPerception` state dict -- ``backbone.*``, ``detector.*``, ``map_head.*``, the names of the
same parts of a `CameraPlanner`, so a planner stage starts from this file by loading them
(`models.loading.load_perception_weights`) -- "config" the resolved config, and the training
state under
"optimizer", "scheduler" (with, per rank, the sampler, the carried detector instances "state"
and map instances "map_state" under "data") and "rng" (per rank).
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor, nn

from stabledrive.camera_types import CameraBatch
from stabledrive.checkpoint import (Stage, restore_rng_state)
from stabledrive.config import Perception, PerceptionConfig, StableDriveConfig, replace
from stabledrive.data.cache import PlanningCache
from stabledrive.data.camera_dataset import detection_targets
from stabledrive.data.map_targets import MapTargetBuilder
from stabledrive.data.sampler import SceneSequentialSampler, scene_segments
from stabledrive.models.loading import (camera_state_from, camera_state_tensors,
                                        perception_from_checkpoint)
from stabledrive.models.perception.backbone import BACKBONE_LEVEL_STRIDES, backbone_parameters
from stabledrive.models.perception.front_end import (CameraPerception, CameraState,
                                                     PerceptionCycle)
from stabledrive.models.perception.instance_bank import encode_boxes, kmeans_anchors
from stabledrive.models.perception.map_head import MapHeadOutput, kmeans_map_anchors
from stabledrive.models.perception.state import DetectorOutput
from stabledrive.progress import progress_bar
from stabledrive.training.distributed import DistributedContext
from stabledrive.training.engine import (TrainResult, build_scheduler, deterministic,
                                         finish_step, open_step_log, optimise)
from stabledrive.training.losses import Losses
from stabledrive.training.perception.heatmap import heatmap_loss, heatmap_targets
from stabledrive.training.perception.losses import DETECTION_TERMS, detection_loss
from stabledrive.training.perception.map_losses import map_loss
from stabledrive.training.perception.matcher import HungarianMatcher, Match
from stabledrive.training.perception.stream import (CameraStep, CameraStream, augments,
                                                    map_target_builder)
from stabledrive.training.precision import autocast, check_precision, grad_scaler, in_float32
from stabledrive.training.run_state import CHECKPOINT_NAME, read_resume, save_run
from stabledrive.training.step_log import LOG_NAME, Meter, StepLog

__all__ = ["MAP_TERMS", "PerceptionTrainResult", "augments", "build_perception_optimizer",
           "camera_indices", "detection_training_anchors", "perception_losses", "resolve_split",
           "train_perception", "training_map_anchors"]
#: The map head's unweighted loss terms, as logged.
MAP_TERMS = ("map_classification", "map_points")
#: The unweighted terms of ``DIR/train_log.csv`` (and ``heatmap`` with the heatmap head).
LOGGED_TERMS = DETECTION_TERMS + MAP_TERMS
#: Config sections that decide a perception run's weights: a resume must match them.
RESUME_SECTIONS = ("data", "perception", "optim", "train")


@dataclass(frozen=True)
class PerceptionTrainResult(TrainResult):
    """What `train_perception` did: the fields of `TrainResult` (its throughput counts the
    samples with all six cameras), and

    Attributes:
        num_samples: training samples (with all six cameras).
    """

    num_samples: int


def resolve_split(cache: PlanningCache, split: str | Sequence[str]) -> str | list[str]:
    """A split name of the cache (or ``all``) as is; otherwise comma-separated scene names."""
    if not isinstance(split, str):
        return list(split)
    if split == "all" or split in cache.manifest["splits"]:
        return split
    return [name.strip() for name in split.split(",") if name.strip()]


def camera_indices(cache: PlanningCache, split: str | Sequence[str]) -> np.ndarray:
    """Time-ordered indices of the split's samples that have all six cameras.

    Raises:
        ValueError: no sample of the split has images.
    """
    indices = cache.split_indices(resolve_split(cache, split))
    with_cameras = indices[cache.arrays["camera_present"][indices].all(axis=1)]
    if len(with_cameras) == 0:
        raise ValueError(f"split {split!r}: none of its {len(indices)} samples has all six "
                         f"camera images (the cache has "
                         f"{int(cache.arrays['camera_present'].all(axis=1).sum())} such samples)")
    return with_cameras


def detection_training_anchors(cache: PlanningCache, indices: Sequence[int] | np.ndarray,
                               num_anchors: int, seed: int) -> Tensor:
    """(N, 10) k-means anchors of the GT boxes of the given samples (lidar frames)."""
    targets = detection_targets(cache, [int(i) for i in indices])
    boxes = encode_boxes(targets.center, targets.size, targets.yaw, targets.velocity)
    return kmeans_anchors(boxes[targets.mask], num_anchors, seed)


def training_map_anchors(builder: MapTargetBuilder, indices: Sequence[int] | np.ndarray,
                         num_instances: int, seed: int) -> Tensor:
    """(M, N, 2) k-means map anchors of the GT polylines of the given samples (lidar frames).

    Raises:
        ValueError: fewer distinct GT polylines than ``num_instances`` (names the setting).
    """
    polylines = [builder.sample(int(i)).points for i in indices]
    return kmeans_map_anchors(np.concatenate(polylines), num_instances, seed)


def build_perception_optimizer(model: nn.Module, cfg: PerceptionConfig, lr: float,
                               weight_decay: float, betas: tuple[float, float] = (0.9, 0.999)
                               ) -> torch.optim.AdamW:
    """AdamW with the ResNet at ``cfg.backbone_lr_mult`` x ``lr`` and everything else at ``lr``;
    weight decay on matrices and convolution kernels only (not on biases, norms, anchors).

    The fused implementation where torch has it for the parameters' device (CUDA; CPU since
    torch 2.4): one kernel for all tensors instead of a Python loop over them, ~4x shorter on a
    ResNet-18 here. Place the model on its device before calling this.
    """
    resnet, rest = backbone_parameters(model)
    anchors = {id(p) for name, p in model.named_parameters() if name.endswith("bank.anchors")}
    groups = []
    for parameters, rate in ((resnet, lr * cfg.backbone_lr_mult), (rest, lr)):
        trainable = [p for p in parameters if p.requires_grad]
        # as build_optimizer: none on vectors, anchors and the SSM's A_log / D
        exempt = {id(p) for p in trainable
                  if p.dim() < 2 or id(p) in anchors or getattr(p, "_no_weight_decay", False)}
        decay = [p for p in trainable if id(p) not in exempt]
        no_decay = [p for p in trainable if id(p) in exempt]
        groups += [{"params": decay, "lr": rate, "weight_decay": weight_decay},
                   {"params": no_decay, "lr": rate, "weight_decay": 0.0}]
    devices = {p.device.type for p in model.parameters()}
    fused = devices <= {"cuda"} or (devices <= {"cpu", "cuda"} and _torch_at_least(2, 4))
    return torch.optim.AdamW([g for g in groups if g["params"]], lr=lr, betas=betas,
                             fused=fused)


def _torch_at_least(major: int, minor: int) -> bool:
    version = tuple(int(part) for part in torch.__version__.split("+")[0].split(".")[:2])
    return version >= (major, minor)


def train_perception(cfg: StableDriveConfig, cache: PlanningCache | str | Path,
                     out_dir: str | Path, split: str | Sequence[str] = "mini_train",
                     device: str | torch.device = "cpu", num_workers: int = 0,
                     show_progress: bool = True, context: DistributedContext | None = None,
                     log_samples: bool = False) -> PerceptionTrainResult:
    """Train the camera front end for ``cfg.train.steps`` steps (module docstring).

    Args:
        cfg: the resolved config (``perception``, ``optim``, ``train`` and ``data`` are read);
            saved with ``model.perception=camera`` whatever it says (an oracle preset too).
        cache: an open planning cache (builder version with camera fields) or its root.
        out_dir: DIR; a ``DIR/checkpoint.pt`` of the same config, split and number of ranks is
            resumed.
        split: a cache split, ``all``, or scene names (a list or a comma-separated string).
        device: where the model trains, for one process (``context`` None).
        num_workers: DataLoader workers decoding the JPEGs (0: in this process).
        show_progress: a tqdm bar (rank 0).
        context: the torchrun process context (`distributed.init_distributed`); its device
            replaces ``device``. None: one process.
        log_samples: also write ``DIR/train_samples.csv`` (every rank's rows; its
            ``history_valid`` column says whether the row used carried instances).

    Raises:
        ValueError: train.amp=fp16 off CUDA, a resume checkpoint of another config, split or
            number of ranks, or a non-finite loss (`engine.NonFiniteLossError`, on every rank).
    """
    context = context or DistributedContext(device=torch.device(device))
    check_precision(cfg.train.amp, context.device)
    # The stage trains the camera front end whatever the preset's planner is: its config.json
    # and checkpoint say camera perception, so loaders take it for what it is.
    cfg = replace(cfg, model=replace(cfg.model, perception=Perception.CAMERA))
    if not isinstance(cache, PlanningCache):
        cache = PlanningCache.open(cache, expected=cfg.data)
    out_dir = Path(out_dir)
    split_record = resolve_split(cache, split)
    resume = read_resume(out_dir / CHECKPOINT_NAME, cfg, Stage.PERCEPTION, split_record,
                         context, RESUME_SECTIONS)
    with deterministic(context.device.type == "cpu"):
        return _train(cfg, cache, out_dir, split_record, context, num_workers, show_progress,
                      log_samples, resume)


class _PerceptionCycle(nn.Module):
    """`CameraPerception.perceive` (and the training-only heatmap head, where the model has
    one: its (B, V, NC, h, w) logits, else None) as a forward: DistributedDataParallel hooks
    ``forward``."""

    def __init__(self, model: CameraPerception) -> None:
        super().__init__()
        self.model = model

    def forward(self, camera: CameraBatch, state: CameraState
                ) -> tuple[PerceptionCycle, Tensor | None]:
        cycle = self.model.perceive(camera, state)
        heatmap = self.model.heatmap
        return cycle, (None if heatmap is None else heatmap(cycle.pyramid))


@dataclass
class _PerceptionRun:
    """Everything one rank trains with.

    Attributes:
        model: the front end (its state dict is the checkpoint's "planner").
        cycle: ``model`` as a module, wrapped in DistributedDataParallel under torchrun.
        state: this rank's carried instances, into the next step.
        sampler_state: the rank's sampler position after the last finished step (DataLoader
            workers draw ahead of it).
    """

    model: CameraPerception
    cycle: nn.Module
    optimizer: torch.optim.AdamW
    scheduler: torch.optim.lr_scheduler.LambdaLR
    state: CameraState
    sampler_state: dict[str, Any]
    extra: dict[str, Any]

    def weights(self) -> dict[str, Any]:
        """The checkpoint's "planner": the front end's state dict, on the CPU."""
        return {"planner": {name: tensor.detach().cpu()
                            for name, tensor in self.model.state_dict().items()}}

    def rank_state(self) -> dict[str, Any]:
        """This rank's sampler position and carried detector and map instances."""
        return {"sampler": self.sampler_state, **camera_state_tensors(self.state)}


def _build_run(cfg: StableDriveConfig, cache: PlanningCache, split: str | list[str],
               context: DistributedContext, maps: MapTargetBuilder,
               resume: dict[str, Any] | None
               ) -> tuple[_PerceptionRun, SceneSequentialSampler, np.ndarray]:
    train_cfg, perception = cfg.train, cfg.perception
    indices = camera_indices(cache, split)
    segments = scene_segments(cache.arrays["scene_name"][indices], indices,
                              train_cfg.segments_per_scene)
    rows = train_cfg.rows_per_rank(context.world_size)
    # Each rank its own segments (the planner stages' sharding), so its carried instances
    # follow its own rows' previous frames.
    sampler = SceneSequentialSampler(segments, rows, rank=context.rank,
                                     world_size=context.world_size, seed=train_cfg.seed)
    torch.manual_seed(train_cfg.seed)  # the same initial weights on every rank
    extra: dict[str, Any] = {"stage": Stage.PERCEPTION.value, "split": split,
                             "num_samples": len(indices), "world_size": context.world_size,
                             "batch_size_per_rank": rows}
    if resume is not None:
        model = perception_from_checkpoint(resume)
    else:
        anchors = detection_training_anchors(cache, indices, perception.detector.num_anchors,
                                             train_cfg.seed)
        map_anchors = training_map_anchors(maps, indices, perception.map.num_instances,
                                           train_cfg.seed)
        extra["anchors"] = f"k-means of the GT boxes of {len(indices)} samples of {split}"
        extra["map_anchors"] = f"k-means of the map GT of {len(indices)} samples of {split}"
        model = CameraPerception(perception, anchors, map_anchors,
                                 max_gap_s=cfg.data.max_continuity_gap_s,
                                 with_heatmap=perception.loss.heatmap_weight > 0)
    model.to(context.device).train()
    optimizer = build_perception_optimizer(model, perception, cfg.optim.lr,
                                           cfg.optim.weight_decay,
                                           (cfg.optim.betas[0], cfg.optim.betas[1]))
    scheduler = build_scheduler(optimizer, train_cfg.steps, cfg.optim)
    state = model.initial_state(rows, context.device)
    if resume is not None:
        optimizer.load_state_dict(resume["optimizer"])
        scheduler.load_state_dict(resume["scheduler"]["lr"])
        data = resume["scheduler"]["data"][context.rank]
        sampler.load_state_dict(data["sampler"])
        state = camera_state_from(data, context.device)
        extra = dict(resume.get("extra", {}))
    cycle: nn.Module = _PerceptionCycle(model)
    if context.is_distributed:
        # Every parameter gets a gradient on every step (both heads' losses cover every
        # decoder layer), so DDP needs no unused-parameter search; it broadcasts rank 0's
        # weights here and averages gradients during the backward pass.
        cycle = nn.parallel.DistributedDataParallel(cycle)
    run = _PerceptionRun(model, cycle, optimizer, scheduler, state, sampler.state_dict(), extra)
    return run, sampler, indices


def _train(cfg: StableDriveConfig, cache: PlanningCache, out_dir: Path, split: str | list[str],
           context: DistributedContext, num_workers: int, show_progress: bool,
           log_samples: bool, resume: dict[str, Any] | None) -> PerceptionTrainResult:
    maps = map_target_builder(cache, cfg.perception.map)
    run, sampler, indices = _build_run(cfg, cache, split, context, maps, resume)
    start = int(resume["step"]) if resume is not None else 0
    stream = CameraStream(cache, sampler, cfg.perception.images, cfg.train.seed, start, maps,
                          context.device, num_workers)
    if resume is not None:  # after the stream: its DataLoader drew a seed
        restore_rng_state(resume["rng"]["ranks"][context.rank])
    columns = ["step", "lr", "loss", *logged_terms(run.model), "grad_norm", "temporal_valid",
               "samples_per_s"]
    log = open_step_log(out_dir, cfg, columns, start if resume is not None else None,
                        log_samples, context)
    try:
        meter = _loop(run, cfg, stream, start, out_dir / CHECKPOINT_NAME, context, log,
                      show_progress, log_samples)
    finally:
        if log is not None:
            log.close()
    return PerceptionTrainResult(checkpoint=out_dir / CHECKPOINT_NAME, log=out_dir / LOG_NAME,
                                 step=max(start, cfg.train.steps),
                                 resumed_from=start if resume is not None else None,
                                 first_loss=meter.first, last_loss=meter.last,
                                 samples_per_s=meter.throughput, num_samples=len(indices))


def _loop(run: _PerceptionRun, cfg: StableDriveConfig, stream: CameraStream, start: int,
          checkpoint_path: Path, context: DistributedContext, log: StepLog | None,
          show_progress: bool, log_samples: bool) -> Meter:
    device, amp, total = context.device, cfg.train.amp, cfg.train.steps
    scaler = grad_scaler(amp, device)
    matcher = HungarianMatcher(cfg.perception.loss)
    parameters = [p for p in run.model.parameters() if p.requires_grad]
    terms = logged_terms(run.model)
    meter = Meter()
    progress = progress_bar(context.is_main and show_progress, total=total, initial=start,
                            desc="train perception", unit="step", dynamic_ncols=True)
    with progress:
        for step in range(start + 1, total + 1):
            began = time.perf_counter()
            rows = next(stream)
            with autocast(amp, device):
                cycle, heatmap = run.cycle(rows.cameras, run.state)
            losses = perception_losses(cycle.detections, cycle.map, rows, matcher,
                                       cfg.perception, heatmap, context)
            tokens = list(rows.cameras.sample_tokens)
            # average=False: one process, or DDP, which averaged during the backward pass.
            step_losses = Losses(losses.total, losses.terms)
            grad_norm, lr = optimise(run, step_losses, parameters, cfg, step, tokens, context,
                                     average=False, scaler=scaler)
            run.state, run.sampler_state = cycle.state, rows.sampler_state
            temporal_valid = cycle.detections.temporal_valid.detach()
            finish_step(run, cfg, Stage.PERCEPTION, step, terms, step_losses,
                        {"temporal_valid": temporal_valid}, temporal_valid, tokens, rows.reset,
                        grad_norm, lr, began, checkpoint_path, context, log, progress,
                        log_samples, meter)
    if total == 0 and start == 0:  # --steps 0: the initialisation, e.g. as an untrained baseline
        save_run(run, cfg, Stage.PERCEPTION, 0, checkpoint_path, context)
    return meter


@dataclass(frozen=True)
class PerceptionLosses:
    """The front end's loss of one cycle.

    Attributes:
        total: () the detection total + the map total, each with its own weights.
        terms: the unweighted ``DETECTION_TERMS`` and ``MAP_TERMS`` -> () (detached).
        matches: the detector's last-layer assignment per row (``DetectionLosses.matches``).
    """

    total: Tensor
    terms: dict[str, Tensor]
    matches: list[Match]


def logged_terms(model: CameraPerception) -> tuple[str, ...]:
    """The loss terms a perception run of ``model`` logs."""
    return LOGGED_TERMS + (("heatmap",) if model.heatmap is not None else ())


def perception_losses(detections: DetectorOutput, polylines: MapHeadOutput, rows: CameraStep,
                      matcher: HungarianMatcher, cfg: PerceptionConfig,
                      heatmap: Tensor | None = None,
                      context: DistributedContext | None = None) -> PerceptionLosses:
    """Detection loss + map loss of one cycle (every decoder layer of both heads), in float32,
    plus ``loss.heatmap_weight`` x the centre-heatmap loss where the (B, V, NC, h, w)
    ``heatmap`` logits of the perception stage's auxiliary head are given.

    The predictions may come from an autocast forward (``train.amp``); they are cast to
    float32 before the Hungarian costs and the losses. In bfloat16 (8 significant bits) the
    costs of neighbouring candidates round to the same value, so the assignment would change
    with rounding, and the focal terms' log(p) and (1 - p)^gamma lose the small probabilities
    that most of the Q x NC background terms consist of; float16 would also overflow.

    Under several ranks (``context``) every term is normalised by the global batch's counts
    (`distributed.global_mean_count`), so that DDP's gradient average is the global batch's.
    """
    detections = dataclasses.replace(
        detections, layers=tuple(in_float32(layer) for layer in detections.layers))
    polylines = dataclasses.replace(
        polylines, layers=tuple(in_float32(layer) for layer in polylines.layers))
    detection = detection_loss(detections, rows.detection, matcher, cfg.loss, context)
    mapping = map_loss(polylines, rows.map, cfg.map, cfg.map_loss, context)
    terms = {name: value.detach() for name, value in detection.terms.items()}
    terms.update({"map_classification": mapping.classification.detach(),
                  "map_points": mapping.points.detach()})
    total = detection.total + mapping.total
    if heatmap is not None:
        cameras = rows.cameras
        target = heatmap_targets(rows.detection, cameras.lidar2img, cameras.image_size,
                                 (heatmap.shape[-2], heatmap.shape[-1]),
                                 BACKBONE_LEVEL_STRIDES[cfg.loss.heatmap_level],
                                 heatmap.shape[2], cameras.camera_mask, cfg.detector.min_depth_m)
        auxiliary = heatmap_loss(heatmap, target, cameras.camera_mask, context)
        terms["heatmap"] = auxiliary.detach()
        total = total + cfg.loss.heatmap_weight * auxiliary
    return PerceptionLosses(total=total, terms=terms, matches=detection.matches)


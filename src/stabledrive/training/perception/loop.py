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
- one process (no torchrun for this stage yet).

Output directory:

    DIR/config.json      the resolved config
    DIR/checkpoint.pt    every ``train.checkpoint_every`` steps and at the end (atomic); an
                         existing one of the same config is resumed (model, optimiser, schedule,
                         sampler position, carried instances, RNG: exact on CPU)
    DIR/train_log.csv    step, lr, loss, the four unweighted detection terms, the two map terms
                         (map_classification, map_points), grad_norm, temporal_valid (fraction
                         of rows that used carried instances), samples_per_s

Checkpoint (`stabledrive.checkpoint` format, stage ``perception``): "planner" holds the
`CameraPerception` state dict -- ``backbone.*``, ``detector.*``, ``map_head.*``, the names of the
same parts of a `CameraPlanner`, so a planner stage starts from this file by loading them
(`load_perception_weights`) -- "config" the resolved config, and the training state under
"optimizer", "scheduler" (with the sampler, the carried detector instances "state" and map
instances "map_state" under "data") and "rng".
"""

from __future__ import annotations

import contextlib
import time
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor, nn
from tqdm import tqdm

from stabledrive.checkpoint import (CheckpointError, Stage, capture_rng_state, load_checkpoint,
                                    restore_rng_state, save_checkpoint)
from stabledrive.config import PerceptionConfig, Precision, StableDriveConfig
from stabledrive.data.cache import PlanningCache
from stabledrive.data.camera_dataset import detection_targets
from stabledrive.data.map_targets import MapTargetBuilder
from stabledrive.data.sampler import SceneSequentialSampler, scene_segments
from stabledrive.models.perception.backbone import BACKBONE_LEVEL_STRIDES, backbone_parameters
from stabledrive.models.perception.detector import CameraDetector
from stabledrive.models.perception.front_end import (CameraPerception, CameraState,
                                                     PerceptionCycle)
from stabledrive.models.perception.instance_bank import encode_boxes, kmeans_anchors
from stabledrive.models.perception.map_head import MapHeadOutput, MapState, kmeans_map_anchors
from stabledrive.models.perception.state import DetectorOutput, PerceptionState
from stabledrive.training.loop import RESUME_IGNORED, _config_differences, _StepLog, lr_factor
from stabledrive.training.perception.heatmap import heatmap_loss, heatmap_targets
from stabledrive.training.perception.losses import DETECTION_TERMS, detection_loss
from stabledrive.training.perception.map_losses import map_loss
from stabledrive.training.perception.matcher import HungarianMatcher, Match
from stabledrive.training.perception.stream import (CameraStep, CameraStream, augments,
                                                    map_target_builder)

__all__ = ["CHECKPOINT_NAME", "LOG_NAME", "MAP_TERMS", "PERCEPTION_PARTS",
           "PerceptionTrainResult", "augments", "build_perception_optimizer", "camera_indices",
           "camera_state_from", "camera_state_tensors", "detector_from_checkpoint",
           "front_end_tensors", "load_perception_weights", "perception_from_checkpoint",
           "perception_losses", "resolve_split", "train_perception", "training_anchors",
           "training_map_anchors"]

CHECKPOINT_NAME = "checkpoint.pt"
CONFIG_NAME = "config.json"
LOG_NAME = "train_log.csv"
#: The front end's submodules, named as in `CameraPerception` and `CameraPlanner`.
PERCEPTION_PARTS = ("backbone", "detector", "map_head")
#: Checkpoints written before the map head held ``perception.backbone.*`` and
#: ``perception.detector.*``; they still load (their map head stays at initialisation).
_LEGACY_PREFIX = "perception."
#: The map head's unweighted loss terms, as logged.
MAP_TERMS = ("map_classification", "map_points")
#: Config sections that decide a perception run's weights: a resume must match them.
RESUME_SECTIONS = ("data", "perception", "optim", "train")


@dataclass(frozen=True)
class PerceptionTrainResult:
    """What `train_perception` did.

    Attributes:
        checkpoint, log: ``DIR/checkpoint.pt`` and ``DIR/train_log.csv``.
        step: optimiser steps taken in total.
        resumed_from: the step this call resumed from (None: fresh start).
        first_loss, last_loss: total loss of the first and last step of this call.
        samples_per_s: mean training throughput of this call.
        num_samples: training samples (with all six cameras).
    """

    checkpoint: Path
    log: Path
    step: int
    resumed_from: int | None
    first_loss: float | None
    last_loss: float | None
    samples_per_s: float | None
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


def training_anchors(cache: PlanningCache, indices: Sequence[int] | np.ndarray, num_anchors: int,
                     seed: int) -> Tensor:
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
    weight decay on matrices and convolution kernels only (not on biases, norms, anchors)."""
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
    return torch.optim.AdamW([g for g in groups if g["params"]], lr=lr, betas=betas)


def front_end_tensors(checkpoint: dict[str, Any]) -> dict[str, Tensor]:
    """The checkpoint's ``backbone.*`` / ``detector.*`` / ``map_head.*`` tensors (legacy
    ``perception.``-prefixed names unprefixed)."""
    state = {}
    for name, tensor in checkpoint["planner"].items():
        name = name[len(_LEGACY_PREFIX):] if name.startswith(_LEGACY_PREFIX) else name
        if name.partition(".")[0] in PERCEPTION_PARTS:
            state[name] = tensor
    return state


def load_perception_weights(module: nn.Module, checkpoint: dict[str, Any],
                            parts: Sequence[str] = PERCEPTION_PARTS) -> int:
    """Load the front-end tensors of a checkpoint into ``module`` (a `CameraPerception`,
    `CameraPlanner` or, with ``parts=("backbone", "detector")``, a `CameraDetector`): each of
    ``parts`` strictly, by name. A checkpoint without map head tensors (written before the map
    head) leaves ``map_head`` at initialisation. Returns the number of tensors loaded.

    Raises:
        CheckpointError: the checkpoint has no backbone or detector tensors.
        RuntimeError: a part's tensors do not fit (torch names the keys).
    """
    state = front_end_tensors(checkpoint)
    loaded = 0
    for part in parts:
        prefix = f"{part}."
        tensors = {name[len(prefix):]: t for name, t in state.items() if name.startswith(prefix)}
        if not tensors:
            if part == "map_head":
                continue
            raise CheckpointError(f"checkpoint of stage {checkpoint.get('stage')!r} has no "
                                  f"'{prefix}*' tensors (not a camera checkpoint)")
        getattr(module, part).load_state_dict(tensors, strict=True)
        loaded += len(tensors)
    return loaded


def _anchor(checkpoint: dict[str, Any], name: str) -> Tensor:
    anchors = front_end_tensors(checkpoint).get(name)
    if anchors is None:
        raise CheckpointError(f"checkpoint of stage {checkpoint.get('stage')!r} has no {name!r}")
    return anchors


def detector_from_checkpoint(checkpoint: dict[str, Any]) -> CameraDetector:
    """Rebuild the `CameraDetector` (backbone + detector) of a perception or camera planner
    checkpoint (its config and weights)."""
    cfg = StableDriveConfig.from_dict(checkpoint["config"])
    model = CameraDetector(cfg.perception, _anchor(checkpoint, "detector.bank.anchors"),
                           max_gap_s=cfg.data.max_continuity_gap_s, load_backbone_weights=False)
    load_perception_weights(model, checkpoint, parts=("backbone", "detector"))
    return model


def perception_from_checkpoint(checkpoint: dict[str, Any]) -> CameraPerception:
    """Rebuild the `CameraPerception` of a perception checkpoint (its config and weights)."""
    cfg = StableDriveConfig.from_dict(checkpoint["config"])
    model = CameraPerception(cfg.perception, _anchor(checkpoint, "detector.bank.anchors"),
                             _anchor(checkpoint, "map_head.anchors"),
                             max_gap_s=cfg.data.max_continuity_gap_s, load_backbone_weights=False,
                             with_heatmap=cfg.perception.loss.heatmap_weight > 0)
    load_perception_weights(model, checkpoint)
    if model.heatmap is not None:
        model.heatmap.load_state_dict({name[len("heatmap."):]: tensor for name, tensor
                                       in checkpoint["planner"].items()
                                       if name.startswith("heatmap.")}, strict=True)
    return model


@contextlib.contextmanager
def _deterministic(enabled: bool) -> Iterator[None]:
    before = torch.are_deterministic_algorithms_enabled()
    torch.use_deterministic_algorithms(enabled or before)
    try:
        yield
    finally:
        torch.use_deterministic_algorithms(before)


def _state_tensors(state: PerceptionState | MapState) -> dict[str, Tensor]:
    return {f.name: getattr(state, f.name).detach().cpu() for f in fields(state)}


def camera_state_tensors(state: CameraState) -> dict[str, dict[str, Tensor]]:
    """The tensors of a `CameraState` as a checkpoint stores them ("state": the detector's,
    "map_state": the map head's)."""
    return {"state": _state_tensors(state.detection), "map_state": _state_tensors(state.map)}


def camera_state_from(data: dict[str, Any], device: torch.device) -> CameraState:
    """The `CameraState` of a checkpoint's per-rank "data" (`camera_state_tensors`)."""
    return CameraState(PerceptionState(**data["state"]),
                       MapState(**data["map_state"])).to(device)


def _read_resume(path: Path, cfg: StableDriveConfig, split: str | list[str]
                 ) -> dict[str, Any] | None:
    if not path.exists():
        return None
    checkpoint = load_checkpoint(path)
    mine = {k: v for k, v in cfg.to_dict().items() if k in RESUME_SECTIONS}
    theirs = {k: v for k, v in checkpoint["config"].items() if k in RESUME_SECTIONS}
    differences = _config_differences(mine, theirs, ignore=RESUME_IGNORED)
    if differences:
        raise ValueError(f"cannot resume from {path}: it was written with another config "
                         f"({len(differences)} differences: {differences[:8]}); use another "
                         "--out directory or the same settings")
    if checkpoint["stage"] != Stage.PERCEPTION.value:
        raise ValueError(f"cannot resume from {path}: it is a {checkpoint['stage']!r} run")
    if checkpoint.get("extra", {}).get("split") != split:
        raise ValueError(f"cannot resume from {path}: it trained on "
                         f"{checkpoint.get('extra', {}).get('split')!r}, this run on {split!r}")
    for key in ("optimizer", "scheduler", "rng"):
        if not checkpoint.get(key):
            raise CheckpointError(f"cannot resume from {path}: it has no {key!r} state")
    return checkpoint


def train_perception(cfg: StableDriveConfig, cache: PlanningCache | str | Path,
                     out_dir: str | Path, split: str | Sequence[str] = "mini_train",
                     device: str | torch.device = "cpu", num_workers: int = 0,
                     show_progress: bool = True) -> PerceptionTrainResult:
    """Train the camera detector for ``cfg.train.steps`` steps (module docstring).

    Args:
        cfg: the resolved config (``perception``, ``optim``, ``train`` and ``data`` are read).
        cache: an open planning cache (builder version with camera fields) or its root.
        out_dir: DIR; a ``DIR/checkpoint.pt`` of the same config and split is resumed.
        split: a cache split, ``all``, or scene names (a list or a comma-separated string).
        device: where the model trains.
        num_workers: DataLoader workers decoding the JPEGs (0: in this process).
        show_progress: a tqdm bar.
    """
    if cfg.train.amp != Precision.NONE:
        raise ValueError(f"train.amp={cfg.train.amp.value}: the perception stage trains in "
                         "float32 (train.amp=none); mixed precision is for the camera planner "
                         "stages")
    if not isinstance(cache, PlanningCache):
        cache = PlanningCache.open(cache, expected=cfg.data)
    device = torch.device(device)
    out_dir = Path(out_dir)
    split_record = resolve_split(cache, split)
    checkpoint_path = out_dir / CHECKPOINT_NAME
    resume = _read_resume(checkpoint_path, cfg, split_record)
    with _deterministic(device.type == "cpu"):
        return _train(cfg, cache, out_dir, split_record, device, num_workers, show_progress,
                      resume)


def _train(cfg: StableDriveConfig, cache: PlanningCache, out_dir: Path,
           split: str | list[str], device: torch.device, num_workers: int,
           show_progress: bool, resume: dict[str, Any] | None) -> PerceptionTrainResult:
    train_cfg, perception = cfg.train, cfg.perception
    indices = camera_indices(cache, split)
    segments = scene_segments(cache.arrays["scene_name"][indices], indices,
                              train_cfg.segments_per_scene)
    sampler = SceneSequentialSampler(segments, train_cfg.batch_size, seed=train_cfg.seed)
    torch.manual_seed(train_cfg.seed)
    maps = map_target_builder(cache, perception.map)
    extra: dict[str, Any] = {"stage": Stage.PERCEPTION.value, "split": split,
                             "num_samples": len(indices), "batch_size": train_cfg.batch_size}
    if resume is not None:
        model = perception_from_checkpoint(resume)
    else:
        anchors = training_anchors(cache, indices, perception.detector.num_anchors,
                                   train_cfg.seed)
        map_anchors = training_map_anchors(maps, indices, perception.map.num_instances,
                                           train_cfg.seed)
        extra["anchors"] = f"k-means of the GT boxes of {len(indices)} samples of {split}"
        extra["map_anchors"] = f"k-means of the map GT of {len(indices)} samples of {split}"
        model = CameraPerception(perception, anchors, map_anchors,
                                 max_gap_s=cfg.data.max_continuity_gap_s,
                                 with_heatmap=perception.loss.heatmap_weight > 0)
    model.to(device).train()
    optimizer = build_perception_optimizer(model, perception, cfg.optim.lr,
                                           cfg.optim.weight_decay,
                                           (cfg.optim.betas[0], cfg.optim.betas[1]))
    total = train_cfg.steps
    scheduler = torch.optim.lr_scheduler.LambdaLR(
        optimizer, lambda step: lr_factor(step, total, cfg.optim))
    state = model.initial_state(train_cfg.batch_size, device)
    start = 0
    if resume is not None:
        optimizer.load_state_dict(resume["optimizer"])
        scheduler.load_state_dict(resume["scheduler"]["lr"])
        data = resume["scheduler"]["data"][0]
        sampler.load_state_dict(data["sampler"])
        state = camera_state_from(data, device)
        extra = dict(resume.get("extra", {}))
        restore_rng_state(resume["rng"]["ranks"][0])
        start = int(resume["step"])

    stream = CameraStream(cache, sampler, perception.images, train_cfg.seed, start, maps,
                          device, num_workers)
    matcher = HungarianMatcher(perception.loss)
    out_dir.mkdir(parents=True, exist_ok=True)
    (out_dir / CONFIG_NAME).write_text(cfg.to_json() + "\n")
    columns = ["step", "lr", "loss", *DETECTION_TERMS, *MAP_TERMS,
               *(["heatmap"] if model.heatmap is not None else []), "grad_norm",
               "temporal_valid", "samples_per_s"]
    log = _StepLog(out_dir, columns, start if resume is not None else None, log_samples=False)
    parameters = [p for p in model.parameters() if p.requires_grad]
    first = last = None
    elapsed, seen = 0.0, 0
    progress = tqdm(total=total, initial=start, desc="train perception", unit="step",
                    disable=not show_progress, dynamic_ncols=True)
    try:
        with progress:
            for step in range(start + 1, total + 1):
                began = time.perf_counter()
                rows = next(stream)
                cycle = model.perceive(rows.cameras, state)
                losses = perception_losses(cycle.detections, cycle.map, rows, matcher,
                                           perception, heatmap_logits(model, cycle))
                if not bool(torch.isfinite(losses.total.detach())):
                    raise ValueError(f"non-finite perception loss at step {step} (samples "
                                     f"{list(rows.cameras.sample_tokens)}); stopped without "
                                     "saving")
                optimizer.zero_grad(set_to_none=True)
                losses.total.backward()
                grad_norm = torch.nn.utils.clip_grad_norm_(parameters, cfg.optim.grad_clip_norm)
                lr = optimizer.param_groups[-1]["lr"]
                optimizer.step()
                scheduler.step()
                state = cycle.state
                seconds = time.perf_counter() - began
                batch_size = rows.cameras.batch_size
                elapsed, seen = elapsed + seconds, seen + batch_size
                loss_value = float(losses.total.detach())
                first = loss_value if first is None else first
                last = loss_value
                row = {"step": step, "lr": lr, "loss": loss_value,
                       **{name: float(value) for name, value in losses.terms.items()},
                       "grad_norm": float(grad_norm),
                       "temporal_valid": float(cycle.detections.temporal_valid.float().mean()),
                       "samples_per_s": batch_size / seconds}
                log.write(row, None, tensorboard=step % train_cfg.log_every == 0)
                if step % train_cfg.log_every == 0:
                    progress.set_postfix(loss=f"{loss_value:.3f}", refresh=False)
                progress.update(1)
                if step % train_cfg.checkpoint_every == 0 or step == total:
                    extra["last_loss"] = loss_value
                    _save(out_dir / CHECKPOINT_NAME, cfg, step, model, optimizer, scheduler,
                          rows.sampler_state, state, extra)
    finally:
        log.close()
    return PerceptionTrainResult(checkpoint=out_dir / CHECKPOINT_NAME, log=out_dir / LOG_NAME,
                                 step=max(start, total),
                                 resumed_from=start if resume is not None else None,
                                 first_loss=first, last_loss=last,
                                 samples_per_s=seen / elapsed if elapsed > 0 else None,
                                 num_samples=len(indices))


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


def heatmap_logits(model: CameraPerception, cycle: PerceptionCycle) -> Tensor | None:
    """The training-only heatmap head on the cycle's pyramid (None without the head)."""
    return None if model.heatmap is None else model.heatmap(cycle.pyramid)


def perception_losses(detections: DetectorOutput, polylines: MapHeadOutput, rows: CameraStep,
                      matcher: HungarianMatcher, cfg: PerceptionConfig,
                      heatmap: Tensor | None = None) -> PerceptionLosses:
    """Detection loss + map loss of one cycle (every decoder layer of both heads), plus
    ``loss.heatmap_weight`` x the centre-heatmap loss where the (B, V, NC, h, w) ``heatmap``
    logits are given (the perception stage's auxiliary head)."""
    detection = detection_loss(detections, rows.detection, matcher, cfg.loss)
    mapping = map_loss(polylines, rows.map, cfg.map, cfg.map_loss)
    terms = {name: value.detach() for name, value in detection.terms.items()}
    terms.update({"map_classification": mapping.classification.detach(),
                  "map_points": mapping.points.detach()})
    total = detection.total + mapping.total
    if heatmap is not None:
        cameras = rows.cameras
        level = cfg.loss.heatmap_level
        target = heatmap_targets(rows.detection, cameras.lidar2img, cameras.image_size,
                                 (heatmap.shape[-2], heatmap.shape[-1]),
                                 BACKBONE_LEVEL_STRIDES[level], heatmap.shape[2],
                                 cameras.camera_mask, cfg.detector.min_depth_m)
        auxiliary = heatmap_loss(heatmap, target, cameras.camera_mask)
        terms["heatmap"] = auxiliary.detach()
        total = total + cfg.loss.heatmap_weight * auxiliary
    return PerceptionLosses(total=total, terms=terms, matches=detection.matches)


def _save(path: Path, cfg: StableDriveConfig, step: int, model: CameraPerception,
          optimizer: torch.optim.Optimizer, scheduler: torch.optim.lr_scheduler.LambdaLR,
          sampler_state: dict[str, Any], state: CameraState, extra: dict[str, Any]) -> None:
    save_checkpoint(path, {
        "config": cfg.to_dict(), "stage": Stage.PERCEPTION.value, "step": step,
        "planner": {name: tensor.detach().cpu() for name, tensor in model.state_dict().items()},
        "optimizer": optimizer.state_dict(),
        "scheduler": {"lr": scheduler.state_dict(),
                      "data": [{"sampler": sampler_state, **camera_state_tensors(state)}]},
        "rng": {"ranks": [capture_rng_state()]},
        "extra": extra,
    })

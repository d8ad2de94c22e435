"""The perception stage: ``stabledrive train --stage perception`` trains the camera detector.

What a run does:

- samples: the split's samples that have all six camera images (the bundled data: the 41
  keyframes of scene-0916 and scene-0061 k0);
- anchors: k-means of those samples' GT boxes (`instance_bank.kmeans_anchors`, seed
  ``train.seed``), stored in the checkpoint as the parameter ``detector.bank.anchors``;
- batches: scene-sequential rows (`data.sampler.SceneSequentialSampler`, as for the planner), so
  each row's carried instances (`PerceptionState`, detached between steps) come from its real
  previous frame; the step where a row starts a new segment resets it. JPEGs are decoded and
  augmented by `data.camera_dataset.CameraDataset` in DataLoader workers (augmentation draw =
  the step number, so a run is reproducible);
- loss: `losses.detection_loss` over every decoder layer; AdamW with the ResNet at
  ``perception.backbone_lr_mult`` times the learning rate (`build_perception_optimizer`), the
  planner's linear warm-up + cosine schedule (``optim``), gradient clipping;
- one process (no torchrun for this stage yet).

Output directory:

    DIR/config.json      the resolved config
    DIR/checkpoint.pt    every ``train.checkpoint_every`` steps and at the end (atomic); an
                         existing one of the same config is resumed (model, optimiser, schedule,
                         sampler position, carried instances, RNG: exact on CPU)
    DIR/train_log.csv    step, lr, loss, the four unweighted terms, grad_norm, temporal_valid
                         (fraction of rows that used carried instances), samples_per_s

Checkpoint (`stabledrive.checkpoint` format, stage ``perception``): "planner" holds the
`CameraDetector` state dict with every name prefixed ``perception.`` -- the name a camera
planner gives its detector submodule, so a planner stage starts from this file by loading the
``perception.*`` tensors (`load_perception_weights`) -- "config" the resolved config, and the
training state under "optimizer", "scheduler" (with the sampler and carried instances under
"data") and "rng".
"""

from __future__ import annotations

import contextlib
import dataclasses
import time
from collections import deque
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
from stabledrive.config import CameraInputConfig, PerceptionConfig, StableDriveConfig
from stabledrive.data.cache import PlanningCache
from stabledrive.data.camera_dataset import (CameraDataset, collate_camera_items,
                                             detection_targets)
from stabledrive.data.sampler import SceneSequentialSampler, scene_segments
from stabledrive.models.perception.backbone import backbone_parameters
from stabledrive.models.perception.detector import CameraDetector
from stabledrive.models.perception.instance_bank import encode_boxes, kmeans_anchors
from stabledrive.models.perception.state import PerceptionState
from stabledrive.training.loop import RESUME_IGNORED, _config_differences, _StepLog, lr_factor
from stabledrive.training.perception.losses import DETECTION_TERMS, detection_loss
from stabledrive.training.perception.matcher import HungarianMatcher

__all__ = ["CHECKPOINT_NAME", "LOG_NAME", "PERCEPTION_PREFIX", "PerceptionTrainResult",
           "augments", "build_perception_optimizer", "camera_indices", "detector_from_checkpoint",
           "load_perception_weights", "resolve_split", "train_perception", "training_anchors"]

CHECKPOINT_NAME = "checkpoint.pt"
CONFIG_NAME = "config.json"
LOG_NAME = "train_log.csv"
#: The name of the detector submodule in a camera planner; prefix of the checkpoint tensors.
PERCEPTION_PREFIX = "perception."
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
        decay = [p for p in trainable if p.dim() >= 2 and id(p) not in anchors]
        no_decay = [p for p in trainable if p.dim() < 2 or id(p) in anchors]
        groups += [{"params": decay, "lr": rate, "weight_decay": weight_decay},
                   {"params": no_decay, "lr": rate, "weight_decay": 0.0}]
    return torch.optim.AdamW([g for g in groups if g["params"]], lr=lr, betas=betas)


def load_perception_weights(module: nn.Module, checkpoint: dict[str, Any]) -> int:
    """Load the ``perception.*`` tensors of a perception checkpoint into ``module``
    (a `CameraDetector`), strictly. Returns the number of tensors loaded."""
    state = {name[len(PERCEPTION_PREFIX):]: tensor
             for name, tensor in checkpoint["planner"].items()
             if name.startswith(PERCEPTION_PREFIX)}
    if not state:
        raise CheckpointError(f"checkpoint of stage {checkpoint.get('stage')!r} has no "
                              f"'{PERCEPTION_PREFIX}*' tensors (not a perception checkpoint)")
    module.load_state_dict(state, strict=True)
    return len(state)


def detector_from_checkpoint(checkpoint: dict[str, Any]) -> CameraDetector:
    """Rebuild the `CameraDetector` of a perception checkpoint (its config and weights)."""
    cfg = StableDriveConfig.from_dict(checkpoint["config"])
    anchors = checkpoint["planner"].get(f"{PERCEPTION_PREFIX}detector.bank.anchors")
    if anchors is None:
        raise CheckpointError("perception checkpoint has no 'perception.detector.bank.anchors'")
    model = CameraDetector(cfg.perception, anchors, max_gap_s=cfg.data.max_continuity_gap_s,
                           load_backbone_weights=False)
    load_perception_weights(model, checkpoint)
    return model


def augments(images: CameraInputConfig) -> bool:
    """Whether the train-time pipeline changes anything (else every draw is the test one)."""
    return (images.flip or images.photometric or tuple(images.resize_range) != (1.0, 1.0)
            or tuple(images.rotation_range_deg) != (0.0, 0.0))


class _MemoizedItems(torch.utils.data.Dataset):
    """A `CameraDataset` whose items are decoded once and kept (in the process that reads it).

    Used when the pipeline has no augmentation, so every draw of a sample is the same: on a
    CPU the JPEG decode and resize of six 1600 x 900 images then costs once per sample, not
    once per step (the bundled 41 frames take ~0.1 GB at 352 x 128).
    """

    def __init__(self, dataset: CameraDataset) -> None:
        self.dataset = dataset
        self.items: dict[int, Any] = {}

    def __len__(self) -> int:
        return len(self.dataset)

    def __getitem__(self, key: tuple[int, int]) -> Any:
        index = int(key[0])
        if index not in self.items:
            self.items[index] = self.dataset[key]
        return self.items[index]


class _StepKeys:
    """The DataLoader's batch sampler: each step's (index, draw) keys, from the main process.

    DataLoader workers run ahead of the training step, so the reset flags and the sampler
    position after each step are queued here and read back in step order.
    """

    def __init__(self, sampler: SceneSequentialSampler, step: int) -> None:
        self.sampler = sampler
        self.step = step
        self.records: deque[tuple[np.ndarray, dict[str, Any]]] = deque()

    def __iter__(self) -> Iterator[list[tuple[int, int]]]:
        while True:
            indices, reset = next(self.sampler)
            self.step += 1
            self.records.append((reset, self.sampler.state_dict()))
            yield [(int(i), self.step) for i in indices]


@contextlib.contextmanager
def _deterministic(enabled: bool) -> Iterator[None]:
    before = torch.are_deterministic_algorithms_enabled()
    torch.use_deterministic_algorithms(enabled or before)
    try:
        yield
    finally:
        torch.use_deterministic_algorithms(before)


def _state_tensors(state: PerceptionState) -> dict[str, Tensor]:
    return {f.name: getattr(state, f.name).detach().cpu() for f in fields(state)}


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
    extra: dict[str, Any] = {"stage": Stage.PERCEPTION.value, "split": split,
                             "num_samples": len(indices), "batch_size": train_cfg.batch_size}
    if resume is not None:
        model = detector_from_checkpoint(resume)
    else:
        anchors = training_anchors(cache, indices, perception.detector.num_anchors,
                                   train_cfg.seed)
        extra["anchors"] = f"k-means of the GT boxes of {len(indices)} samples of {split}"
        model = CameraDetector(perception, anchors, max_gap_s=cfg.data.max_continuity_gap_s)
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
        state = PerceptionState(**data["state"]).to(device)
        extra = dict(resume.get("extra", {}))
        restore_rng_state(resume["rng"]["ranks"][0])
        start = int(resume["step"])

    dataset: torch.utils.data.Dataset = CameraDataset(cache, perception.images, train=True,
                                                      seed=train_cfg.seed)
    if not augments(perception.images) and num_workers == 0:
        dataset = _MemoizedItems(dataset)  # type: ignore[arg-type]
    keys = _StepKeys(sampler, start)
    loader = torch.utils.data.DataLoader(dataset, batch_sampler=keys, num_workers=num_workers,
                                         collate_fn=collate_camera_items)
    matcher = HungarianMatcher(perception.loss)
    out_dir.mkdir(parents=True, exist_ok=True)
    (out_dir / CONFIG_NAME).write_text(cfg.to_json() + "\n")
    columns = ["step", "lr", "loss", *DETECTION_TERMS, "grad_norm", "temporal_valid",
               "samples_per_s"]
    log = _StepLog(out_dir, columns, start if resume is not None else None, log_samples=False)
    parameters = [p for p in model.parameters() if p.requires_grad]
    first = last = None
    elapsed, seen = 0.0, 0
    batches = iter(loader)
    progress = tqdm(total=total, initial=start, desc="train perception", unit="step",
                    disable=not show_progress, dynamic_ncols=True)
    try:
        with progress:
            for step in range(start + 1, total + 1):
                began = time.perf_counter()
                cameras, targets = next(batches)
                reset, sampler_state = keys.records.popleft()
                cameras = dataclasses.replace(cameras, reset=torch.from_numpy(reset)).to(device)
                targets = targets.to(device)
                output, new_state = model(cameras, state)
                losses = detection_loss(output, targets, matcher, perception.loss)
                if not bool(torch.isfinite(losses.total.detach())):
                    raise ValueError(f"non-finite perception loss at step {step} (samples "
                                     f"{list(cameras.sample_tokens)}); stopped without saving")
                optimizer.zero_grad(set_to_none=True)
                losses.total.backward()
                grad_norm = torch.nn.utils.clip_grad_norm_(parameters, cfg.optim.grad_clip_norm)
                lr = optimizer.param_groups[-1]["lr"]
                optimizer.step()
                scheduler.step()
                state = new_state.detach()
                seconds = time.perf_counter() - began
                elapsed, seen = elapsed + seconds, seen + cameras.batch_size
                loss_value = float(losses.total.detach())
                first = loss_value if first is None else first
                last = loss_value
                row = {"step": step, "lr": lr, "loss": loss_value,
                       **{name: float(losses.terms[name].detach()) for name in DETECTION_TERMS},
                       "grad_norm": float(grad_norm),
                       "temporal_valid": float(output.temporal_valid.float().mean()),
                       "samples_per_s": cameras.batch_size / seconds}
                log.write(row, None, tensorboard=step % train_cfg.log_every == 0)
                if step % train_cfg.log_every == 0:
                    progress.set_postfix(loss=f"{loss_value:.3f}", refresh=False)
                progress.update(1)
                if step % train_cfg.checkpoint_every == 0 or step == total:
                    extra["last_loss"] = loss_value
                    _save(out_dir / CHECKPOINT_NAME, cfg, step, model, optimizer, scheduler,
                          sampler_state, state, extra)
    finally:
        log.close()
    return PerceptionTrainResult(checkpoint=out_dir / CHECKPOINT_NAME, log=out_dir / LOG_NAME,
                                 step=max(start, total),
                                 resumed_from=start if resume is not None else None,
                                 first_loss=first, last_loss=last,
                                 samples_per_s=seen / elapsed if elapsed > 0 else None,
                                 num_samples=len(indices))


def _save(path: Path, cfg: StableDriveConfig, step: int, model: CameraDetector,
          optimizer: torch.optim.Optimizer, scheduler: torch.optim.lr_scheduler.LambdaLR,
          sampler_state: dict[str, Any], state: PerceptionState, extra: dict[str, Any]) -> None:
    save_checkpoint(path, {
        "config": cfg.to_dict(), "stage": Stage.PERCEPTION.value, "step": step,
        "planner": {PERCEPTION_PREFIX + name: tensor.detach().cpu()
                    for name, tensor in model.state_dict().items()},
        "optimizer": optimizer.state_dict(),
        "scheduler": {"lr": scheduler.state_dict(),
                      "data": [{"sampler": sampler_state, "state": _state_tensors(state)}]},
        "rng": {"ranks": [capture_rng_state()]},
        "extra": extra,
    })

"""Inference cost of an imported SparseDrive checkpoint's cycle, whole and per part (issue #24).

The checkpoint is ``stabledrive ckpt import --from sparsedrive`` output (``config.sparsedrive``);
its model runs one eval-mode cycle at batch 1 on six cameras, with the carried instances and the
motion queue of a previous cycle (the steady state), and each part then runs alone on the inputs
it had in that cycle:

    backbone             ResNet on the six images
    neck                 FPN
    detection head       Sparse4D detection head (temporal instances, deformable aggregation)
                         and its post-processing (class x centerness top-k)
    map head             Sparse4D map head and its (instance, class) top-k
    motion-planning head instance queue, agent / map / ego interaction, refinement, and the
                         motion and planning decoders (collision-aware rescore)

The depth branch is a training-only auxiliary (upstream's forward does not run it at test
time): its parameters are counted in neither the cycle nor a part. Parameters, FLOPs and
latencies are measured as ``evaluation.cost`` does (FlopCounterMode has no formula for
``grid_sample``, so the heads' bilinear reads are not in their FLOPs).

The inputs are synthetic but shaped as a nuScenes frame: seeded normal images of the config's
size and six pinhole cameras 60 degrees apart at the lidar origin (the cost does not depend on
the pixel values or calibration, only on the sizes).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping
from typing import Any

import torch
from torch import nn

from stabledrive.evaluation.cost_measurement import (CycleCost, PartCost, count_flops,
                                                     count_parameters, measure_cost,
                                                     median_latency_ms)
from stabledrive.models.perception.sparsedrive_outputs import top_detections, top_map_instances
from stabledrive.models.sparsedrive.checkpoint_import import CONFIG_KEY, sparsedrive_from_checkpoint
from stabledrive.models.sparsedrive.head import FrameInputs
from stabledrive.camera_types import CameraBatch
from stabledrive.models.sparsedrive.model import SparseDrive, SparseDriveState
from stabledrive.models.sparsedrive.planner import (SparseDriveCycleState, SparseDrivePlanner,
                                                    frame_inputs)

__all__ = ["is_sparsedrive_checkpoint", "planner_part_costs", "sparsedrive_cycle_cost",
           "synthetic_frame"]

NUM_CAMERAS = 6
FRAME_INTERVAL_S = 0.5  # nuScenes keyframes
STRAIGHT = 2  # command one-hot index [right, left, straight]


def is_sparsedrive_checkpoint(checkpoint: Mapping[str, Any]) -> bool:
    """Whether a loaded checkpoint is an imported SparseDrive model (``config.sparsedrive``
    alone; a trained planner's config has every section, ``model`` among them)."""
    config = checkpoint.get("config")
    return isinstance(config, dict) and CONFIG_KEY in config and "model" not in config


def synthetic_frame(width: int, height: int, timestamp: float,
                    device: torch.device) -> tuple[torch.Tensor, FrameInputs]:
    """Images (1, 6, 3, H, W) and the frame's inputs: pinhole cameras (focal W / 2 px) at the
    lidar origin facing 0, 60, ..., 300 degrees from the lidar's forward (+y) axis, identity
    pose, command straight."""
    generator = torch.Generator().manual_seed(0)
    images = torch.randn(1, NUM_CAMERAS, 3, height, width, generator=generator)
    intrinsic = torch.eye(4, dtype=torch.float32)
    intrinsic[0, 0] = intrinsic[1, 1] = width / 2
    intrinsic[0, 2], intrinsic[1, 2] = width / 2, height / 2
    projections = []
    for camera in range(NUM_CAMERAS):
        angle = 2 * math.pi * camera / NUM_CAMERAS
        cam_from_lidar = torch.eye(4, dtype=torch.float32)
        cam_from_lidar[:3, :3] = torch.tensor([
            [math.cos(angle), math.sin(angle), 0.0],  # camera x: right
            [0.0, 0.0, -1.0],  # camera y: down
            [-math.sin(angle), math.cos(angle), 0.0]])  # camera z: viewing direction
        projections.append(intrinsic @ cam_from_lidar)
    pose = torch.eye(4, dtype=torch.float64)[None]
    command = torch.zeros(1, 3)
    command[0, STRAIGHT] = 1.0
    frame = FrameInputs(projection_mat=torch.stack(projections)[None].to(device),
                        image_wh=torch.tensor([[[float(width), float(height)]] * NUM_CAMERAS],
                                              device=device),
                        timestamp=torch.tensor([timestamp], dtype=torch.float64, device=device),
                        global_from_lidar=pose.to(device), lidar_from_global=pose.to(device),
                        command=command.to(device))
    return images.to(device), frame


def sparsedrive_cycle_cost(name: str, checkpoint: Mapping[str, Any], image_size: tuple[int, int],
                           device: str = "cpu", warmup: int = 1, repeats: int = 3,
                           source: str = "checkpoint") -> CycleCost:
    """The cycle's and each part's parameters, FLOPs and latency (module docstring).

    Args:
        name: the row's label.
        checkpoint: a loaded ``ckpt import`` checkpoint (``config.sparsedrive``).
        image_size: (width, height) of the network input [px]: the paper's 704 x 256, or less
            to measure faster (the report says which).
        device: torch device; warmup / repeats: untimed and timed runs of each measurement.
        source: the checkpoint's file, named by the errors of `sparsedrive_from_checkpoint`.
    """
    target = torch.device(device)
    model = sparsedrive_from_checkpoint(checkpoint, source=source).eval().to(target)
    for parameter in model.parameters():
        parameter.requires_grad_(False)
    width, height = image_size
    first_images, first_frame = synthetic_frame(width, height, 0.0, target)
    images, frame = synthetic_frame(width, height, FRAME_INTERVAL_S, target)
    with torch.no_grad():
        _, previous = model(first_images, first_frame, None)

    def cycle() -> Any:
        return model(images, frame, previous)

    deployed: list[nn.Module] = [model.img_backbone, model.img_neck, model.head]
    whole = measure_cost(name, cycle, deployed, len(model.state_dict()), target, 1, warmup,
                         repeats)
    parts = part_costs(model, images, frame, previous, warmup, repeats, target)
    return CycleCost(whole, parts, memory_kind="", image_size=(width, height))


def part_costs(model: SparseDrive, images: torch.Tensor, frame: FrameInputs,
               previous: SparseDriveState, warmup: int, repeats: int, device: torch.device
               ) -> tuple[PartCost, ...]:
    """Each part alone on the inputs it has in the cycle (module docstring)."""
    head = model.head
    config = model.config
    flat = images.flatten(end_dim=1)
    with torch.no_grad():
        backbone_levels = model.img_backbone(flat)
        feature_maps = model.extract_feat(images)
        det, _ = head.det_head(feature_maps, frame, previous.det)
        map_output, _ = head.map_head(feature_maps, frame, previous.map)

    def detection() -> Any:
        output, _ = head.det_head(feature_maps, frame, previous.det)
        quality = output.quality[-1]
        assert quality is not None
        return top_detections(output.classification[-1], quality, output.prediction[-1],
                              config.det.num_output)

    def mapping() -> Any:
        output, _ = head.map_head(feature_maps, frame, previous.map)
        return top_map_instances(output.classification[-1], output.prediction[-1])

    parts: list[tuple[str, Callable[[], Any], list[nn.Module]]] = [
        ("backbone", lambda: model.img_backbone(flat), [model.img_backbone]),
        ("neck", lambda: model.img_neck(backbone_levels), [model.img_neck]),
        ("detection head", detection, [head.det_head]),
        ("map head", mapping, [head.map_head]),
    ]
    if hasattr(head, "motion_plan_head"):
        parts.append(("motion-planning head",
                      lambda: model.plan(feature_maps, frame, det, map_output, previous.motion),
                      [head.motion_plan_head]))
    return tuple(PartCost(part, count_parameters(owners), count_flops(fn),
                          median_latency_ms(fn, warmup, repeats, device))
                 for part, fn, owners in parts)


def planner_part_costs(model: SparseDrivePlanner, camera: CameraBatch, command: torch.Tensor,
                       state: SparseDriveCycleState, cycle: Callable[[], Any],
                       warmup: int, repeats: int, device: torch.device) -> tuple[PartCost, ...]:
    """The parts of a SparseDrive planner's cycle (one row, ``state`` its previous cycle):
    upstream's parts (`part_costs`) and the planning memory alone on the inputs it had in
    ``cycle`` (SMM's share; the motion-planning head part runs without it)."""
    captured: dict[str, Any] = {}

    def keep(module: nn.Module, args: tuple[Any, ...]) -> None:
        captured["memory"] = args

    hook = model.memory.register_forward_pre_hook(keep)
    try:
        with torch.no_grad():
            cycle()
    finally:
        hook.remove()
    previous = state.perception[0] or SparseDriveState()
    parts = part_costs(model, camera.images, frame_inputs(camera, command), previous, warmup,
                       repeats, device)
    memory = PartCost("memory", count_parameters([model.memory]),
                      count_flops(lambda: model.memory(*captured["memory"])),
                      median_latency_ms(lambda: model.memory(*captured["memory"]), warmup,
                                        repeats, device))
    return parts + (memory,)

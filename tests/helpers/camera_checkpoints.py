"""Small camera planner checkpoints for tests (random weights, the checkpoint format).

A randomly initialised ``CameraPlanner`` of a tiny config (ResNet-18 at 192 x 64, few anchors,
two decoder layers) saved with ``save_checkpoint`` as a trained stage would be; and the oracle
planner of the same ``ModelConfig`` for comparisons.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import torch

from stabledrive.checkpoint import Stage, save_checkpoint
from stabledrive.config import (CAMERA_SMOKE, BackboneKind, CameraInputConfig, DetectorConfig,
                                MapHeadConfig, ModelConfig, Perception, PerceptionConfig,
                                ScaffoldConfig, StableDriveConfig)
from stabledrive.models.camera_planner import CameraPlanner
from stabledrive.models.perception.instance_bank import kmeans_anchors
from stabledrive.models.perception.map_head import default_map_anchors
from stabledrive.models.planner import Planner

MODEL = ModelConfig(d_model=32, num_heads=4, num_blocks=1, ffn_ratio=2, max_agents=8,
                    max_polylines=4, perception=Perception.CAMERA)
PERCEPTION = PerceptionConfig(
    backbone=BackboneKind.RESNET18, backbone_weights="none", d_model=32,
    detector=DetectorConfig(num_anchors=24, num_temporal_instances=8, num_layers=2,
                            num_heads=4, num_groups=4, num_learned_points=2, dropout=0.0),
    images=CameraInputConfig(image_width=192, image_height=64, resize_range=(1.0, 1.0),
                             rotation_range_deg=(0.0, 0.0), flip=False, photometric=False),
    map=MapHeadConfig(num_instances=12, num_temporal_instances=4, num_layers=2, num_heads=4,
                      num_groups=4, keypoint_heights_m=(0.0,), num_learned_offsets=1,
                      dropout=0.0))
CONFIG = dataclasses.replace(CAMERA_SMOKE, model=MODEL, perception=PERCEPTION,
                             scaffold=ScaffoldConfig(d_model=MODEL.d_model))


def plan_anchors(cfg: ModelConfig = MODEL) -> torch.Tensor:
    """(C, K, T, 2) anchors: K straight lines forward at 0.5 .. 3 m per step."""
    speeds = torch.linspace(0.5, 3.0, cfg.num_modes)
    steps = torch.arange(1, cfg.horizon_steps + 1).float()
    lines = torch.stack([torch.zeros(cfg.num_modes, cfg.horizon_steps),
                         speeds[:, None] * steps[None, :]], dim=-1)
    return lines.expand(cfg.num_commands, -1, -1, -1).clone()


def camera_planner(cfg: StableDriveConfig = CONFIG, seed: int = 0) -> CameraPlanner:
    """A randomly initialised camera planner of ``cfg`` (deterministic for ``seed``)."""
    torch.manual_seed(seed)
    boxes = torch.cat([torch.randn(64, 3) * 10, torch.zeros(64, 3), torch.zeros(64, 1),
                       torch.ones(64, 1), torch.zeros(64, 2)], dim=1)
    p = cfg.perception
    return CameraPlanner(cfg.model, p, plan_anchors(cfg.model),
                         kmeans_anchors(boxes, p.detector.num_anchors, seed),
                         default_map_anchors(p.map.num_instances, p.map.num_points, p.map.roi_m),
                         max_gap_s=cfg.data.max_continuity_gap_s,
                         load_backbone_weights=False).eval()


def oracle_planner(cfg: StableDriveConfig = CONFIG, seed: int = 0) -> Planner:
    """The oracle planner of the same model config (``perception=oracle``)."""
    torch.manual_seed(seed)
    model = dataclasses.replace(cfg.model, perception=Perception.ORACLE)
    return Planner(model, plan_anchors(model)).eval()


def save_camera_checkpoint(path: Path, cfg: StableDriveConfig = CONFIG, seed: int = 0,
                           stage: Stage = Stage.BASE, scaffold: dict | None = None) -> Path:
    """Write a random camera planner of ``cfg`` as a checkpoint of ``stage``."""
    payload = {"config": cfg.to_dict(), "stage": stage, "step": 0,
               "planner": camera_planner(cfg, seed).state_dict()}
    if scaffold is not None:
        payload["scaffold"] = scaffold
    save_checkpoint(path, payload)
    return path


def save_oracle_checkpoint(path: Path, cfg: StableDriveConfig = CONFIG, seed: int = 0) -> Path:
    """Write the oracle planner of ``cfg``'s model config as a base checkpoint."""
    oracle = dataclasses.replace(cfg, model=dataclasses.replace(cfg.model,
                                                                perception=Perception.ORACLE))
    save_checkpoint(path, {"config": oracle.to_dict(), "stage": Stage.BASE, "step": 0,
                           "planner": oracle_planner(cfg, seed).state_dict()})
    return path


def save_perception_checkpoint(path: Path, cfg: StableDriveConfig = CONFIG, seed: int = 0
                               ) -> Path:
    """Write the random front end (backbone, detector, map head) of ``cfg``'s camera planner as
    a perception-stage checkpoint (what ``train --stage perception`` writes)."""
    parts = ("backbone.", "detector.", "map_head.")
    weights = {name: tensor for name, tensor in camera_planner(cfg, seed).state_dict().items()
               if name.startswith(parts)}
    save_checkpoint(path, {"config": cfg.to_dict(), "stage": Stage.PERCEPTION, "step": 0,
                           "planner": weights})
    return path

"""The camera end-to-end planner (SPEC §9): six images -> detection, online map, ego instance ->
the StableDrive planner.

``CameraPlanner(batch, camera, state, memory, command) -> (output, new_memory, new_state)``:

1. ``backbone`` (ResNet + FPN) turns the six images into a feature pyramid;
2. ``detector`` (sparse temporal detector) and ``map_head`` (online map) decode instances from
   it, each carrying its instances across cycles in ``CameraState`` under the planner memory's
   continuity rule;
3. ``ego_instance`` reads the front camera's coarsest level;
4. ``planner`` (the oracle planner's heads, memory and selection, with a
   ``CameraSceneEncoder`` as its encoder) plans from the top detections and map instances,
   rescoring with detection confidence.

``batch`` supplies the ego's past poses, scene id, timestamp, pose and reset flag; the camera
path never reads its GT agents or map (``CameraScene.batch`` replaces them with the perceived
ones). State-dict layout: ``backbone.*``, ``detector.*``, ``map_head.*``, ``ego_instance.*``,
``planner.*`` (the planner's own layout: ``planner.anchors``, ``planner.encoder.*``,
``planner.memory.*`` ...). No scaffold tensor lives here.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import torch
from torch import Tensor, nn

from stabledrive.config import ModelConfig, Perception, PerceptionConfig
from stabledrive.models.perception.backbone import CameraBackbone
from stabledrive.models.perception.camera_encoder import CameraScene, CameraSceneEncoder
from stabledrive.models.perception.containers import CAMERA_CHANNELS, CameraBatch
from stabledrive.models.perception.detector import SparseDetector
from stabledrive.models.perception.ego_instance import EgoInstance
from stabledrive.models.perception.map_head import MapHead, MapHeadOutput, MapState
from stabledrive.models.perception.state import DetectorOutput, PerceptionState
from stabledrive.models.planner import Planner
from stabledrive.types import MemoryState, PlanOutput, SceneBatch

__all__ = ["CameraPlanOutput", "CameraPlanner", "CameraState"]


@dataclass(frozen=True)
class CameraState:
    """The perception instances carried between cycles (beside the planner's ``MemoryState``).

    Attributes:
        detection: the detector's carried instances.
        map: the map head's carried instances.
    """

    detection: PerceptionState
    map: MapState

    def detach(self) -> CameraState:
        return CameraState(self.detection.detach(), self.map.detach())

    def select_rows(self, rows: Tensor) -> CameraState:
        return CameraState(self.detection.select_rows(rows), self.map.select_rows(rows))

    def put_rows(self, rows: Tensor, part: CameraState) -> CameraState:
        """A new state with ``rows`` replaced by ``part`` (inputs untouched)."""
        def put(full: object, new: object) -> object:
            changes = {}
            for f in dataclasses.fields(full):  # type: ignore[arg-type]
                value = getattr(full, f.name).clone()
                value[rows] = getattr(new, f.name)
                changes[f.name] = value
            return dataclasses.replace(full, **changes)  # type: ignore[type-var]
        return CameraState(put(self.detection, part.detection),  # type: ignore[arg-type]
                           put(self.map, part.map))  # type: ignore[arg-type]


@dataclass(frozen=True)
class CameraPlanOutput:
    """Everything one camera cycle produced.

    Attributes:
        plan: the planner's ``PlanOutput`` (agents = the top detections, in ``scene.batch``).
        detections: the detector's per-layer output (detection losses).
        map: the map head's per-layer output (map losses).
        scene: the camera encoder's ``CameraScene`` (tokens, perceived batch, confidence).
    """

    plan: PlanOutput
    detections: DetectorOutput
    map: MapHeadOutput
    scene: CameraScene


class CameraPlanner(nn.Module):
    """Camera perception + the StableDrive planner (module docstring).

    Args:
        model: the planner config (``perception`` must be ``camera``).
        perception: the camera front end's config.
        plan_anchors: (C, K, T, 2) plan anchors [m] (``compute_anchors``).
        detection_anchors: (N, 10) instance-bank anchors (``kmeans_anchors``).
        map_anchors: (M, N, 2) map anchors [m] (``kmeans_map_anchors`` /
            ``default_map_anchors``).
        max_gap_s: the continuity rule's largest time step [s] (``data.max_continuity_gap_s``).
        load_backbone_weights: load ``perception.backbone_weights`` (False when a checkpoint's
            weights follow anyway).
    """

    def __init__(self, model: ModelConfig, perception: PerceptionConfig, plan_anchors: Tensor,
                 detection_anchors: Tensor, map_anchors: Tensor, max_gap_s: float = 1.0,
                 load_backbone_weights: bool = True) -> None:
        super().__init__()
        if model.perception != Perception.CAMERA:
            raise ValueError("CameraPlanner: needs model.perception=camera (got "
                             f"{model.perception.value})")
        D, V = perception.d_model, len(CAMERA_CHANNELS)
        self.model_cfg, self.perception_cfg = model, perception
        self.backbone = CameraBackbone(perception.backbone, D, perception.backbone_weights
                                       if load_backbone_weights else "none",
                                       perception.resolved_backbone_norm)
        self.detector = SparseDetector(perception.detector, D, detection_anchors, V, max_gap_s)
        self.map_head = MapHead(perception.map, D, map_anchors, V, max_gap_s)
        self.ego_instance = EgoInstance(D)
        encoder = CameraSceneEncoder(model, D, perception.map.classes, perception.map.num_points)
        self.planner = Planner(model, plan_anchors, encoder=encoder)

    def initial_state(self, batch_size: int, device: torch.device | str | None = None
                      ) -> CameraState:
        """Empty perception state of ``batch_size`` rows (every row invalid)."""
        where = self.planner.anchors.device if device is None else device
        return CameraState(self.detector.initial_state(batch_size, where),
                           self.map_head.initial_state(batch_size, where))

    def initial_memory(self, batch_size: int, device: torch.device | str | None = None
                       ) -> MemoryState:
        return self.planner.initial_memory(batch_size, device)

    def forward(self, batch: SceneBatch, camera: CameraBatch, state: CameraState,
                memory: MemoryState, command: Tensor
                ) -> tuple[CameraPlanOutput, MemoryState, CameraState]:
        """One camera planning cycle.

        Args:
            batch: this cycle's planner inputs (the ego's past, scene, time, pose, reset).
            camera: the same samples' camera inputs.
            state: the previous cycle's perception state (``initial_state`` at the start).
            memory: the previous cycle's planner memory (``initial_memory`` at the start).
            command: (B, C) one-hot; selects the branch only.

        Returns:
            The cycle's outputs, the new planner memory and the new perception state (both
            detached).
        """
        if tuple(camera.sample_tokens) != tuple(batch.sample_tokens):
            raise ValueError("CameraPlanner: the camera batch and the planner batch describe "
                             f"different samples ({camera.sample_tokens[:2]}... vs "
                             f"{batch.sample_tokens[:2]}...)")
        for name in ("scene_ids", "timestamps_us"):
            if not torch.equal(getattr(camera, name), getattr(batch, name)):
                raise ValueError(f"CameraPlanner: CameraBatch.{name} and SceneBatch.{name} "
                                 "disagree")
        # A reset asked of either drops both the perception state and the planner memory.
        camera = dataclasses.replace(camera, reset=camera.reset | batch.reset)
        batch = dataclasses.replace(batch, reset=camera.reset)
        pyramid = self.backbone(camera.images)
        detections, detection_state = self.detector(pyramid, camera, state.detection)
        polylines, map_state = self.map_head(pyramid, camera, state.map)
        ego = self.ego_instance(pyramid, camera.camera_mask)
        scene = self.planner.encoder(batch, detections.final, polylines.final, ego)
        plan, new_memory = self.planner.plan(scene.tokens, scene.batch, memory, command,
                                             scene.agent_confidence)
        output = CameraPlanOutput(plan=plan, detections=detections, map=polylines, scene=scene)
        return output, new_memory, CameraState(detection_state, map_state).detach()

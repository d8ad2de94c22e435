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

``batch`` supplies the scene id, timestamp, pose and reset flag (and the ego's past poses, read
only with the ``model.ego_history_input`` ablation); the camera path never reads its GT agents
or map (``CameraScene.batch`` replaces them with the perceived
ones). State-dict layout: ``backbone.*``, ``detector.*``, ``map_head.*``, ``ego_instance.*``,
``planner.*`` (the planner's own layout: ``planner.anchors``, ``planner.encoder.*``,
``planner.memory.*`` ...). No scaffold tensor lives here.

``CameraCyclePlanner`` puts it behind the planning-cycle protocol (``models.protocol``): its
state is ``CameraPlannerState`` (the planner memory and the perception state, reset together),
its inputs the batch, the camera batch and the command.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from numpy.typing import NDArray
from torch import Tensor

from stabledrive.camera_types import CameraBatch
from stabledrive.config import ModelConfig, Perception, PerceptionConfig, PlanPrior
from stabledrive.models.perception.camera_encoder import CameraScene, CameraSceneEncoder
from stabledrive.models.perception.instance_bank import decode_boxes
from stabledrive.models.perception.ego_instance import EgoInstance
from stabledrive.models.perception.front_end import CameraPerception, CameraState
from stabledrive.models.perception.map_head import MapHeadOutput
from stabledrive.models.perception.state import DetectorOutput
from stabledrive.models.perception_record import PerceptionRecord
from stabledrive.models.planner import Planner
from stabledrive.models.protocol import CycleInputs, CycleOutput, Device
from stabledrive.types import MemoryState, PlanOutput, SceneBatch

__all__ = ["CameraCyclePlanner", "CameraPlanOutput", "CameraPlanner", "CameraPlannerState",
           "CameraState"]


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


class CameraPlanner(CameraPerception):
    """Camera perception + the StableDrive planner (module docstring).

    The backbone, detector and map head (and ``initial_state``, ``perceive``) come from
    ``front_end.CameraPerception``, so a perception checkpoint's tensors load by name.

    Args:
        model: the planner config (``perception`` must be ``camera``).
        plan_anchors: (C, K, T, 2) plan anchors [m] (``compute_anchors``).
        perception, detection_anchors, map_anchors, max_gap_s, load_backbone_weights: the
            front end's (``CameraPerception``).
    """

    def __init__(self, model: ModelConfig, perception: PerceptionConfig, plan_anchors: Tensor,
                 detection_anchors: Tensor, map_anchors: Tensor, max_gap_s: float = 1.0,
                 load_backbone_weights: bool = True) -> None:
        if model.perception != Perception.CAMERA:
            raise ValueError("CameraPlanner: needs model.perception=camera (got "
                             f"{model.perception.value})")
        if model.plan_prior == PlanPrior.VELOCITY and not model.ego_history_input:
            raise ValueError("CameraPlanner: model.plan_prior=velocity reads the ego's previous "
                             "pose, which the camera planner reads only with the ablation "
                             "model.ego_history_input=true; set model.plan_prior=anchor (or "
                             "turn the ablation on)")
        super().__init__(perception, detection_anchors, map_anchors, max_gap_s,
                         load_backbone_weights)
        D = perception.d_model
        self.model_cfg = model
        self.ego_instance = EgoInstance(D)
        encoder = CameraSceneEncoder(model, D, perception.map.classes, perception.map.num_points)
        self.planner = Planner(model, plan_anchors, encoder=encoder)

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
        cycle = self.perceive(camera, state)
        ego = self.ego_instance(cycle.pyramid, camera.camera_mask)
        scene = self.planner.encoder(batch, cycle.detections.final, cycle.map.final, ego)
        plan, new_memory = self.planner.plan(scene.tokens, scene.batch, memory, command,
                                             scene.agent_confidence)
        output = CameraPlanOutput(plan=plan, detections=cycle.detections, map=cycle.map,
                                  scene=scene)
        return output, new_memory, cycle.state


@dataclass(frozen=True)
class CameraPlannerState:
    """What a camera planner carries between cycles (B rows).

    Attributes:
        memory: the planner's ``MemoryState``.
        perception: the detector's and the map head's carried instances (``CameraState``).
    """

    memory: MemoryState
    perception: CameraState


class CameraCyclePlanner:
    """The ``CameraPlanner`` behind the planning-cycle protocol (``models.protocol``).

    ``step`` needs ``inputs.camera``; its output's ``batch`` is the perceived batch and
    ``agent_confidence`` the detection confidence the planner rescored with, so ``reselect``
    plans among the same agents.
    """

    perception = Perception.CAMERA

    def __init__(self, model: CameraPlanner) -> None:
        self.model = model
        self.model_config = model.model_cfg
        self.camera_inputs = model.perception_cfg.images  # the image pipeline it was trained on

    def initial_state(self, batch_size: int, device: Device = None) -> CameraPlannerState:
        return CameraPlannerState(self.model.initial_memory(batch_size, device),
                                  self.model.initial_state(batch_size, device))

    def step(self, inputs: CycleInputs, state: CameraPlannerState
             ) -> tuple[CycleOutput, CameraPlannerState]:
        if inputs.camera is None:
            raise ValueError("CameraCyclePlanner.step: the camera planner needs the cycle's "
                             "camera batch (CycleInputs.camera)")
        output, memory, perception = self.model(inputs.batch, inputs.camera, state.perception,
                                                state.memory, inputs.command)
        scene = output.scene
        return (CycleOutput(plan=output.plan, batch=scene.batch,
                            agent_confidence=scene.agent_confidence, perception=output),
                CameraPlannerState(memory, perception))

    def empty_perception_record(self, count: int, max_boxes: int) -> PerceptionRecord:
        """A `PerceptionRecord` of zeros for ``count`` samples: the top ``max_boxes`` boxes
        (at most one per anchor) and every map instance."""
        model = self.model
        boxes = min(max_boxes, int(model.detector.bank.anchors.shape[0]))
        M, Np = model.map_head.anchors.shape[:2]
        return PerceptionRecord.zeros(count, boxes, int(M), int(Np),
                                      len(model.perception_cfg.map.classes))

    def record_perception(self, record: PerceptionRecord, where: NDArray[np.int64],
                          output: CycleOutput) -> None:
        """One cycle's final-layer boxes (the most confident first) and map instances into the
        rows ``where`` of ``record`` (in place)."""
        perceived: CameraPlanOutput = output.perception
        final = perceived.detections.final
        scores = final.scores  # (B, Q)
        keep = scores.topk(record.box_score.shape[1], dim=1).indices  # (B, Q), descending
        centre, size, yaw, velocity = (x.double() for x in decode_boxes(final.boxes))

        def take(values: Tensor) -> NDArray[Any]:
            index = keep.reshape(keep.shape + (1,) * (values.dim() - 2))
            return values.gather(1, index.expand(keep.shape + values.shape[2:])).cpu().numpy()

        record.detection_valid[where] = perceived.detections.temporal_valid.cpu().numpy()
        record.map_valid[where] = perceived.map.temporal_valid.cpu().numpy()
        record.box_center[where] = take(centre)
        record.box_size[where] = take(size)
        record.box_yaw[where] = take(yaw)
        record.box_velocity[where] = take(velocity)
        record.box_label[where] = take(final.labels)
        record.box_score[where] = take(scores)
        record.map_points[where] = perceived.map.final.points.cpu().numpy()
        record.map_class_logits[where] = perceived.map.final.class_logits.cpu().numpy()

    def reselect(self, output: CycleOutput, positions: Tensor, command: Tensor
                 ) -> tuple[Tensor, Tensor]:
        plan = output.plan
        return self.model.planner.select(positions, plan.logits, command, output.batch,
                                         plan.agent_increments, plan.agent_logits,
                                         output.agent_confidence)

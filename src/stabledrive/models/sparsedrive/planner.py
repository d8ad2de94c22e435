"""SparseDrive-S as StableDrive's camera planner: the planning memory on its plan queries.

``SparseDrivePlanner`` is `SparseDrive` (the upstream module tree, so an imported checkpoint's
tensors load by name) plus one module of ours, ``memory`` (``model.memory``: none / SMM /
momentum, `models.memory`), applied to the motion-planning head's plan queries right before its
refinement (`MotionPlanningHead.forward`'s ``plan_memory`` hook):

    r_t = history_validity(memory, camera)            # same scene, 0 < dt <= 1 s, no reset
    q~  = memory(q, memory, r_t)                       # (B, C, K, D); q~ = q where r_t = 0
    plan logits, increments = refine(q~)               # upstream's heads read q~
    memory' = write_memory(memory, q~, logits, camera)

so the plan heads, their losses, the scaffold (MSTS reads q~ and the cached q^) and the memory
are the oracle planner's, on SparseDrive's queries. With ``model.memory=none`` the forward is
upstream's exactly (``NoMemory`` returns q).

Decisions of ours:

- The perception heads' carried instances follow upstream's rule (|dt| <= 2 s) and, in
  addition, are dropped on a new scene or a reset (`FrameInputs.keep_history`); a frame none
  of whose rows continues starts from no state at all, as upstream's first frame. The memory
  keeps its own rule (0 < dt <= 1 s, `models.memory.history_validity`).
- The plan is upstream's decision (`planning_decoder.decode_planning`: the command's branch,
  collision-aware rescoring against detections of confidence >= 0.5 moving along their most
  likely forecast), on the memory-enhanced plans.
- `SparseDriveCyclePlanner` plays each row on its own: the motion head's instance queue grows
  frame by frame (1 .. queue_length entries), so rows that started at different frames cannot
  share one batch. Training batches rows that start together (`training.sparsedrive.loop`).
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
from stabledrive.config import CameraInputConfig, ModelConfig, Perception
from stabledrive.config.sparsedrive import SparseDriveConfig, check_planner_sizes
from stabledrive.models.memory import (MemoryReadout, build_memory, clear_invalid_rows,
                                       history_validity, write_memory)
from stabledrive.models.protocol import CycleInputs, CycleOutput, Device, state_rows
from stabledrive.models.perception_record import PerceptionRecord
from stabledrive.models.sparsedrive.head import FrameInputs
from stabledrive.models.sparsedrive.model import SparseDrive, SparseDriveOutput, SparseDriveState
from stabledrive.models.sparsedrive.planning_decoder import decode_planning
from stabledrive.types import MemoryState, PlanOutput

__all__ = ["SparseDriveCyclePlanner", "SparseDriveCycleState", "SparseDrivePlanOutput",
           "SparseDrivePlanner", "frame_inputs", "play_rows"]


def frame_inputs(camera: CameraBatch, command: Tensor | None = None,
                 keep_history: Tensor | None = None) -> FrameInputs:
    """The heads' per-frame inputs of a ``CameraBatch`` (projections, image size, time, pose).

    Args:
        camera: B samples (``lidar2img`` of the augmented images; camera 0 the front one).
        command: (B, 3) one-hot [right, left, straight], or None.
        keep_history: (B,) bool, False drops a row's carried instances (`FrameInputs`).
    """
    height, width = camera.image_size
    batch, num_cams = camera.lidar2img.shape[:2]
    image_wh = camera.lidar2img.new_tensor([float(width), float(height)]).expand(
        batch, num_cams, 2)
    global_from_lidar = camera.lidar2global.double()
    return FrameInputs(projection_mat=camera.lidar2img, image_wh=image_wh,
                       timestamp=camera.timestamps_us.double() * 1e-6,
                       global_from_lidar=global_from_lidar,
                       lidar_from_global=torch.linalg.inv(global_from_lidar),
                       command=command, keep_history=keep_history)


@dataclass(frozen=True)
class SparseDrivePlanOutput:
    """One cycle of the SparseDrive planner.

    Attributes:
        plan: the planner-protocol view (`PlanOutput`: plans (B, C, K, T, 2) in the current
            lidar frame [m], q~, the cached q^, r_t; agents = all N detection instances, their
            forecasts cut to the plan's T steps).
        sparsedrive: every head's raw and decoded outputs (`SparseDriveOutput`; its
            ``planning`` is the decision ``plan.selected`` came from).
    """

    plan: PlanOutput
    sparsedrive: SparseDriveOutput


class SparseDrivePlanner(SparseDrive):
    """SparseDrive-S with StableDrive's planning memory (module docstring).

    Args:
        config: the SparseDrive model (``with_motion_plan`` required).
        model: the planner fields (memory kind, history frames, sizes: `check_planner_sizes`).
    """

    def __init__(self, config: SparseDriveConfig, model: ModelConfig) -> None:
        check_planner_sizes(config, model)
        super().__init__(config)
        self.model_cfg = model
        self.memory = build_memory(model)

    def initial_memory(self, batch_size: int, device: Device = None) -> MemoryState:
        """An empty planner memory of ``batch_size`` rows (every row invalid)."""
        cfg = self.model_cfg
        device = self.head.motion_plan_head.plan_anchor.device if device is None else device
        return MemoryState.initial(batch_size, cfg.history_frames, cfg.num_commands,
                                   cfg.num_modes, cfg.d_model, device=device)

    def forward(self, camera: CameraBatch, command: Tensor,  # type: ignore[override]
                state: SparseDriveState | None, memory: MemoryState
                ) -> tuple[SparseDrivePlanOutput, SparseDriveState, MemoryState]:
        """One planning cycle of B rows.

        Args:
            camera: the current frame's images and calibration (``reset`` drops both states).
            command: (B, C) one-hot; the plan decision's branch only.
            state: the heads' carried instances from the previous cycle, or None.
            memory: the planner memory from the previous cycle (``initial_memory``).

        Returns:
            The cycle's outputs, the heads' new state and the new memory (both detached).
        """
        cfg = self.model_cfg
        B, C, K, D = camera.batch_size, cfg.num_commands, cfg.num_modes, cfg.d_model
        # The heads' rule (SPEC 9.1): same scene, no reset, |dt| <= 2 s (the banks check dt).
        continues = (memory.valid[:, -1] & (memory.scene_ids == camera.scene_ids)
                     & ~camera.reset)
        if not bool(continues.any()):
            state = None  # upstream's first frame: nothing carried
        history_valid = history_validity(memory, camera)  # (B,) r_t, the memory's rule
        memory = clear_invalid_rows(memory, history_valid)
        readouts: list[MemoryReadout] = []

        def plan_memory(plan_query: Tensor) -> Tensor:  # (B, 1, C*K, D)
            readout = self.memory(plan_query.reshape(B, C, K, D), memory, history_valid)
            readouts.append(readout)
            return readout.queries.reshape(B, 1, C * K, D)

        frame = frame_inputs(camera, command, keep_history=continues)
        output, new_state = super().forward(camera.images, frame, state, plan_memory)
        motion, planning = output.motion, output.planning
        assert motion is not None and planning is not None  # with_motion_plan and a command
        readout = readouts[-1]
        T = cfg.horizon_steps
        increments = motion.plan_increments[-1].reshape(B, C, K, T, 2)
        logits = motion.plan_logits[-1].reshape(B, C, K)
        previous = torch.where(history_valid[:, None, None, None], memory.queries[:, -1],
                               torch.zeros_like(memory.queries[:, -1]))
        plan = PlanOutput(
            increments=increments, positions=increments.cumsum(dim=-2), logits=logits,
            selected=planning.final_plan, selected_mode=planning.mode,
            agent_increments=motion.motion_increments[-1][..., :T, :],
            agent_logits=motion.motion_logits[-1], queries=readout.queries,
            previous_queries=previous, history_valid=history_valid,
            history_weights=readout.history_weights)
        new_memory = write_memory(memory, readout.queries, logits, camera)
        return SparseDrivePlanOutput(plan=plan, sparsedrive=output), new_state, new_memory

    def reselect(self, output: SparseDriveOutput, positions: Tensor, command: Tensor
                 ) -> tuple[Tensor, Tensor]:
        """Upstream's plan decision on other positions (B, C, K, T, 2) [m] (the scaffold's
        refined plans): selected (B, T, 2) [m] and the mode (B,)."""
        motion = output.motion
        assert motion is not None
        B, C, K, T, _ = positions.shape
        increments = torch.diff(positions, dim=-2, prepend=torch.zeros_like(positions[..., :1, :]))
        det = output.det
        decision = decode_planning(
            motion.plan_logits[-1], increments.reshape(B, 1, C * K, T, 2), command,
            motion.motion_logits[-1], motion.motion_increments[-1], det.prediction[-1],
            det.classification[-1].sigmoid().max(dim=-1).values, K,
            self.config.motion.use_rescore)
        return decision.final_plan, decision.mode


def play_rows(model: SparseDrivePlanner, camera: CameraBatch, command: Tensor,
              states: tuple[SparseDriveState | None, ...], memory: MemoryState
              ) -> tuple[list[SparseDrivePlanOutput], tuple[SparseDriveState, ...], MemoryState]:
    """Each of the B rows through ``model`` on its own (module docstring): the rows' outputs,
    their heads' new states and the rows' new memory (B rows again)."""
    outputs, carried, memories = [], [], []
    for row in range(camera.batch_size):
        index = torch.tensor([row], device=command.device)
        output, state, row_memory = model(state_rows(camera, index), command[row:row + 1],
                                          states[row], state_rows(memory, index))
        outputs.append(output)
        carried.append(state)
        memories.append(row_memory)
    return outputs, tuple(carried), MemoryState.collate(memories)


@dataclass(frozen=True)
class SparseDriveCycleState:
    """What the SparseDrive planner carries between cycles.

    Attributes:
        memory: the planner memory (B rows).
        perception: one entry per row: that row's carried head instances (None before its
            first frame or after a reset).
    """

    memory: MemoryState
    perception: tuple[SparseDriveState | None, ...]


class SparseDriveCyclePlanner:
    """``SparseDrivePlanner`` behind the planning-cycle protocol (``models.protocol``).

    ``step`` plays each row on its own (module docstring) and concatenates the rows' outputs;
    ``CycleOutput.perception`` holds the rows' ``SparseDrivePlanOutput`` (a tuple) and
    ``CycleOutput.batch`` the input batch (the plan's agents are the detection instances,
    which a ``SceneBatch`` does not describe).

    Args:
        model: the planner.
        camera_inputs: the image pipeline its checkpoint was trained with.
    """

    perception = Perception.CAMERA

    def __init__(self, model: SparseDrivePlanner, camera_inputs: CameraInputConfig) -> None:
        self.model = model
        self.model_config = model.model_cfg
        self.camera_inputs = camera_inputs  # the image pipeline it was trained on

    def initial_state(self, batch_size: int, device: Device = None) -> SparseDriveCycleState:
        return SparseDriveCycleState(self.model.initial_memory(batch_size, device),
                                     (None,) * batch_size)

    def step(self, inputs: CycleInputs, state: SparseDriveCycleState
             ) -> tuple[CycleOutput, SparseDriveCycleState]:
        camera = inputs.camera
        if not isinstance(camera, CameraBatch):
            raise ValueError("SparseDriveCyclePlanner.step: the camera planner needs the "
                             "cycle's camera batch (CycleInputs.camera)")
        if tuple(camera.sample_tokens) != tuple(inputs.batch.sample_tokens):
            raise ValueError("SparseDriveCyclePlanner: the camera batch and the planner batch "
                             f"describe different samples ({camera.sample_tokens[:2]}... vs "
                             f"{inputs.batch.sample_tokens[:2]}...)")
        camera = dataclasses.replace(camera, reset=camera.reset | inputs.batch.reset)
        rows, perception, memory = play_rows(self.model, camera, inputs.command,
                                             state.perception, state.memory)
        plan = PlanOutput.collate([row.plan for row in rows])
        new_state = SparseDriveCycleState(memory, perception)
        return CycleOutput(plan=plan, batch=inputs.batch, perception=tuple(rows)), new_state

    def empty_perception_record(self, count: int, max_boxes: int) -> PerceptionRecord:
        """A `PerceptionRecord` of zeros for ``count`` samples: the top ``max_boxes`` decoded
        detections (of the ``num_output`` upstream keeps) and every map instance."""
        cfg = self.model.config
        return PerceptionRecord.zeros(count, min(max_boxes, cfg.det.num_output),
                                      cfg.map.num_anchor, cfg.map.num_sample,
                                      cfg.map.num_classes)

    def record_perception(self, record: PerceptionRecord, where: NDArray[np.int64],
                          output: CycleOutput) -> None:
        """One cycle's detections and map into the rows ``where`` of ``record`` (in place).

        Boxes are upstream's decoded detections, best first (`top_detections`: score = class x
        centerness); their size slots (length, width, height) become the record's width,
        length, height. Map instances are the last layer's polylines and class logits.
        """
        Q = record.box_score.shape[1]
        for row, result in zip(where.tolist(), output.perception):
            sd: SparseDriveOutput = result.sparsedrive
            boxes = sd.detections.boxes[0, :Q].double().cpu()  # (Q, 10)
            record.box_center[row] = boxes[:, 0:3].numpy()
            record.box_size[row] = boxes[:, [4, 3, 5]].numpy()
            record.box_yaw[row] = boxes[:, 6].numpy()
            record.box_velocity[row] = boxes[:, 7:9].numpy()
            record.box_label[row] = sd.detections.labels[0, :Q].cpu().numpy()
            record.box_score[row] = sd.detections.scores[0, :Q].cpu().numpy()
            record.detection_valid[row] = sd.det.temporal_mask is not None and bool(
                sd.det.temporal_mask[0])
            record.map_valid[row] = sd.map.temporal_mask is not None and bool(
                sd.map.temporal_mask[0])
            points = sd.map.prediction[-1][0].detach().cpu()  # (M, Np * 2)
            record.map_points[row] = points.reshape(points.shape[0], -1, 2).numpy()
            record.map_class_logits[row] = sd.map.classification[-1][0].detach().cpu().numpy()

    def reselect(self, output: CycleOutput, positions: Tensor, command: Tensor
                 ) -> tuple[Tensor, Tensor]:
        rows: tuple[Any, ...] = output.perception
        chosen = [self.model.reselect(row.sparsedrive, positions[i:i + 1], command[i:i + 1])
                  for i, row in enumerate(rows)]
        return torch.cat([c[0] for c in chosen]), torch.cat([c[1] for c in chosen])

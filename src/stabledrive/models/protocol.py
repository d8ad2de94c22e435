"""The planning-cycle protocol every deployable planner follows, oracle or camera.

``planner.initial_state(B, device) -> state``; ``planner.step(inputs, state) -> (output,
new_state)``: one planning cycle of B rows, the state (planner memory, and with camera
perception the carried perception instances) owned by the caller (``models.runner``,
``evaluation.cost``, the NAVSIM agent). ``planner.reselect(output, positions, command)`` re-runs
the selection on refined positions (the MSTS scaffold of the T1-on variant).

``OracleCyclePlanner`` (``models.planner``), ``CameraCyclePlanner`` (``models.camera_planner``)
and ``SparseDriveCyclePlanner`` (``models.sparsedrive.planner``) are the implementations, thin
adapters over the modules whose own ``forward`` the training code calls (the camera ones also
follow ``PerceptionCyclePlanner``: they record their own perception outputs);
``models.loading.load_planner`` builds any of them from a checkpoint. A state is a frozen
dataclass (possibly nested) of tensors with a leading batch dim: ``state_rows`` /
``put_state_rows`` regroup it by batch row whatever the kind.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any, Optional, Protocol, TypeVar, Union, cast

import numpy as np
import torch
from numpy.typing import NDArray
from torch import Tensor, nn

from stabledrive.config import CameraInputConfig, ModelConfig, Perception
from stabledrive.models.perception_record import PerceptionRecord
from stabledrive.types import PlanOutput, SceneBatch

__all__ = ["CycleInputs", "CycleOutput", "CyclePlanner", "PerceptionCyclePlanner", "put_state_rows",
           "state_rows"]

State = TypeVar("State")
Device = Union[torch.device, str, None]


@dataclass(frozen=True)
class CycleInputs:
    """One cycle's inputs of B rows.

    Attributes:
        batch: the planner inputs (``SceneBatch``: ego past, scene, time, pose, reset; with
            oracle perception also the GT agents and map the encoder reads).
        command: (B, C) float32 one-hot [right, left, straight]; picks the branch only.
        camera: the same samples' ``CameraBatch`` (six images, calibration) with camera
            perception; None with oracle perception.
    """

    batch: SceneBatch
    command: Tensor
    camera: Any = None


@dataclass(frozen=True)
class CycleOutput:
    """What one cycle produced.

    Attributes:
        plan: the planner's ``PlanOutput`` (plans in the current lidar frame [m]).
        batch: the batch the plan's agents are in: the input batch (oracle) or the perceived
            one (camera: the top detections replace the GT agents).
        agent_confidence: (B, A) float32 detection confidence of each agent of ``batch``
            (camera), None = every valid agent is certain (oracle).
        perception: the camera planner's whole ``CameraPlanOutput`` (detections, map,
            scene); None with oracle perception.
    """

    plan: PlanOutput
    batch: SceneBatch
    agent_confidence: Optional[Tensor] = None
    perception: Any = None


class CyclePlanner(Protocol[State]):
    """A deployable planner played cycle by cycle (module docstring).

    Attributes:
        model: the underlying module (``Planner`` or ``CameraPlanner``).
        model_config: its ``ModelConfig`` (agents, polylines, horizon read from the cache).
        perception: ``oracle`` or ``camera``: which inputs ``step`` needs.
    """

    @property
    def model(self) -> nn.Module: ...

    @property
    def model_config(self) -> ModelConfig: ...

    @property
    def perception(self) -> Perception: ...

    def initial_state(self, batch_size: int, device: Device = None) -> State:
        """The state of ``batch_size`` rows before any cycle (every row invalid)."""
        ...

    def step(self, inputs: CycleInputs, state: State) -> tuple[CycleOutput, State]:
        """One cycle: the outputs and the state for the next cycle (detached)."""
        ...

    def reselect(self, output: CycleOutput, positions: Tensor, command: Tensor
                 ) -> tuple[Tensor, Tensor]:
        """Selection on ``positions`` (B, C, K, T, 2) [m] instead of the cycle's own, against
        the agents the cycle planned among: selected (B, T, 2) [m], selected_mode (B,)."""
        ...


class PerceptionCyclePlanner(CyclePlanner[State], Protocol):
    """A camera ``CyclePlanner`` (``perception`` is ``camera``): it also names the image
    pipeline it was trained on and records its own perception outputs for the evaluation.

    Attributes:
        camera_inputs: the image pipeline (size, crop) its ``CameraBatch`` must come from.
    """

    @property
    def camera_inputs(self) -> CameraInputConfig: ...

    def empty_perception_record(self, count: int, max_boxes: int) -> PerceptionRecord:
        """A ``PerceptionRecord`` of zeros for ``count`` samples, at most ``max_boxes`` boxes
        each."""
        ...

    def record_perception(self, record: PerceptionRecord, where: NDArray[np.int64],
                          output: CycleOutput) -> None:
        """One cycle's detections and map (``output.perception``) into the rows ``where`` of
        ``record`` (in place)."""
        ...


def state_rows(state: State, rows: Tensor) -> State:
    """The rows ``rows`` (an index tensor) of a state (a new state; ``state`` untouched).

    A tensor's rows are its first dim; a tuple holds one entry per row (any value: e.g. a
    row's own carried instances, which other rows cannot share a tensor with).
    """
    value: Any = state
    if isinstance(value, Tensor):
        return cast(State, value[rows])
    if isinstance(value, tuple):
        return cast(State, tuple(value[int(row)] for row in rows.tolist()))
    return cast(State, dataclasses.replace(value, **{
        f.name: state_rows(getattr(value, f.name), rows) for f in dataclasses.fields(value)}))


def put_state_rows(full: State, rows: Tensor, part: State) -> State:
    """``full`` with its rows ``rows`` replaced by ``part`` (a new state; inputs untouched)."""
    value: Any = full
    if isinstance(value, Tensor):
        value = value.clone()
        value[rows] = part
        return cast(State, value)
    if isinstance(value, tuple):
        entries = list(value)
        for row, entry in zip(rows.tolist(), cast(tuple, part)):
            entries[int(row)] = entry
        return cast(State, tuple(entries))
    return cast(State, dataclasses.replace(value, **{
        f.name: put_state_rows(getattr(value, f.name), rows, getattr(part, f.name))
        for f in dataclasses.fields(value)}))

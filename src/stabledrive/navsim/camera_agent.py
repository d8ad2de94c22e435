"""A NAVSIM agent that trains and runs the SparseDrive camera planner from NAVSIM's cameras.

``StableDriveCameraAgent`` (Hydra: ``_target_: stabledrive.navsim.camera_agent.
StableDriveCameraAgent``) is NAVSIM's ``AbstractAgent`` (v1.1 and v2.2 interfaces; NAVSIM is
imported only when the class is asked for) around a `SparseDrivePlanner` and, for the msts
stage, the `MotionStageScaffold`. It is a sensor-only agent (``requires_scene=False``): its
features are the history frames' images, calibration, ego poses and driving command
(`builders.agent_input_features`; the ego status is not a planner input, as in our config).

* ``forward`` plays each row's history frames oldest first from an empty memory (NAVSIM scores
  tokens in any order), the earlier frames without gradients (the memory is detached between
  steps on nuScenes too). In training with the stream keys (`navsim.streaming`: features of
  `stream_order.StreamDataset`, ``stabledrive navsim train``) it instead runs one cycle per row
  on the current frame from the row's memory and instances carried across the log's frames
  (``streams``, detached, off the state_dict). Either way it returns ``trajectory`` (B, 8, 3):
  the current frame's selected plan (6 s) cut to NAVSIM's 4 s through
  `agent.lidar_plan_to_navsim`, plus the raw outputs under ``OUTPUTS_KEY`` for
  ``compute_loss`` (NAVSIM's Lightning module only passes them on);
* ``compute_loss``: our training losses (`training.sparsedrive.loop.sparsedrive_step_losses`,
  the scaffold's terms in msts) on targets of the current frame: ego future = the trajectory
  target (8 of the 12 plan steps known), boxes, velocities and motion of the annotations, the
  command from the features. Map targets are empty: they need NAVSIM's map API, which the
  mini log has no map for; the map head then trains on "no element";
* ``get_optimizers``: our AdamW (backbone at ``perception.backbone_lr_mult``) + warm-up/cosine
  schedule stepped every optimiser step; clip with the Trainer's ``gradient_clip_val``.
"""

from __future__ import annotations

import functools
import inspect
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Dict, List, Optional, Sequence, Tuple, Union

import numpy as np
import torch
from torch import Tensor, nn

from stabledrive.checkpoint import Stage, load_checkpoint, save_checkpoint
from stabledrive.config import StableDriveConfig, get_preset, to_dict
from stabledrive.data.sparsedrive_targets import (EGO_STATUS_DIMS, NO_MAP_LABEL, NUM_COMMANDS,
                                                  SparseDriveTargets)
from stabledrive.models.sparsedrive.planner import SparseDrivePlanner, SparseDrivePlanOutput
from stabledrive.navsim.agent import (INSTALL_HINT, NAVSIM_NUM_POSES, NAVSIM_STEP_S,
                                      ego_from_lidar, lidar_plan_to_navsim)
from stabledrive.navsim import builders
from stabledrive.navsim.builders import (CAMERA_FIELDS, DEFAULT_MAX_BOXES,
                                         box_future_targets, camera_batch, scene_targets,
                                         sensor_config_fields)
from stabledrive.navsim.stream_order import IDENTITY_BUILDER_NAME, sample_identity_targets
from stabledrive.navsim.streaming import (STREAM_RESET_KEY, RowStream, row_features,
                                          scaffold_refinement, stream_cycles)
from stabledrive.navsim.tracking import NUSCENES_REAR_AXLE_TO_LIDAR_M
from stabledrive.training.engine import build_scheduler
from stabledrive.training.run import config_for_stage
from stabledrive.training.scaffold import MotionStageScaffold, ScaffoldOutput
from stabledrive.training.sparsedrive.loop import (build_sparsedrive_optimizer, mean_losses,
                                                   sparsedrive_step_losses)
from stabledrive.types import MemoryState, Targets

#: The predictions key of the per-row raw outputs (``compute_loss`` reads them).
OUTPUTS_KEY = "stabledrive_rows"


@dataclass(frozen=True)
class AgentRow:
    """One row's current-frame outputs of ``forward``.

    Attributes:
        output: the planner's outputs (plans in the current lidar frame).
        refined: the scaffold's refinement of the current command's branch (msts), else None.
    """

    output: SparseDrivePlanOutput
    refined: Optional[ScaffoldOutput]


def agent_config(preset: str = "sparsedrive-smoke", stage: str = Stage.SMM.value,
                 overrides: Sequence[str] = (), num_cameras: int = len(CAMERA_FIELDS)
                 ) -> StableDriveConfig:
    """The agent's resolved config: a SparseDrive preset at a training stage (its memory kind)
    reading ``num_cameras`` cameras (``sparsedrive.num_cams``), then ``section.field=value``
    overrides.

    Raises:
        ValueError: the config is not the SparseDrive camera planner, plans < 4 s, or an
            override sets another camera count than the agent loads.
    """
    cfg = config_for_stage(get_preset(preset), stage,
                           [f"sparsedrive.num_cams={num_cameras}", *overrides])
    if cfg.sparsedrive.num_cams != num_cameras:
        raise ValueError(f"sparsedrive.num_cams={cfg.sparsedrive.num_cams}: the agent loads "
                         f"{num_cameras} cameras (its cameras argument)")
    if not cfg.uses_sparsedrive:
        raise ValueError(f"preset {preset!r}: the NAVSIM camera agent trains the SparseDrive "
                         "camera planner (perception.architecture=sparsedrive)")
    horizon_s = cfg.model.horizon_steps * cfg.data.step_s
    if horizon_s < NAVSIM_NUM_POSES * NAVSIM_STEP_S:
        raise ValueError(f"model.horizon_steps: plans {horizon_s:g} s ahead; NAVSIM needs "
                         f"{NAVSIM_NUM_POSES * NAVSIM_STEP_S:g} s")
    return cfg


def camera_rows(cameras: Sequence[str]) -> List[int]:
    """Indices into the features' camera axis (``CAMERA_FIELDS``) of ``cameras``, in
    ``CAMERA_FIELDS`` order (the front camera first, as the model wants)."""
    unknown = [name for name in cameras if name not in CAMERA_FIELDS]
    if unknown or not cameras:
        raise ValueError(f"cameras: expected a non-empty subset of {CAMERA_FIELDS}, got "
                         f"{list(cameras)}")
    return [index for index, name in enumerate(CAMERA_FIELDS) if name in cameras]


def plan_rows(model: SparseDrivePlanner, scaffold: Optional[MotionStageScaffold],
              features: Dict[str, Tensor], cameras: Sequence[int]) -> List[AgentRow]:
    """Each row's current-frame outputs: its history frames played oldest first from an empty
    memory, only the current frame with gradients (module docstring).

    Args:
        model: the planner (train or eval mode, as the caller set it).
        scaffold: the msts scaffold, or None.
        features: batched features (``builders.FEATURE_KEYS``; F history frames).
        cameras: the camera rows the model reads (``camera_rows``); each must have an image.
    """
    images = features["camera_images"]
    B, F = int(images.shape[0]), int(images.shape[1])
    device = images.device
    rows = []
    for row in range(B):
        selected = row_features(features, row, cameras)
        state = None
        memory: MemoryState = model.initial_memory(1, device)
        output: Optional[SparseDrivePlanOutput] = None
        command = torch.zeros(1, NUM_COMMANDS, device=device)
        for frame in range(F):
            camera = camera_batch(selected, frame, (f"row{row}",),
                                  torch.tensor([row])).to(device)
            command = torch.nn.functional.one_hot(selected["command"][:, frame],
                                                  NUM_COMMANDS).to(images.dtype)
            with torch.set_grad_enabled(torch.is_grad_enabled() and frame == F - 1):
                output, state, memory = model(camera, command, state, memory)
        assert output is not None
        rows.append(AgentRow(output, scaffold_refinement(scaffold, output, command)))
    return rows


def navsim_trajectory(rows: Sequence[AgentRow],
                      rear_axle_to_lidar_m: float = NUSCENES_REAR_AXLE_TO_LIDAR_M) -> Tensor:
    """(B, 8, 3) float32 CPU NAVSIM poses (rear axle x, y, heading in the current ego frame)
    of the rows' selected plans."""
    selected = torch.cat([row.output.plan.selected for row in rows])  # (B, T, 2)
    poses = lidar_plan_to_navsim(selected.detach().double().cpu().numpy(),
                                 rear_axle_to_lidar_m)
    return torch.from_numpy(poses).to(torch.float32)


def agent_predictions(model: SparseDrivePlanner, scaffold: Optional[MotionStageScaffold],
                      features: Dict[str, Tensor], cameras: Sequence[int],
                      rear_axle_to_lidar_m: float = NUSCENES_REAR_AXLE_TO_LIDAR_M
                      ) -> Dict[str, Any]:
    """``forward``'s predictions: ``trajectory`` (B, 8, 3) and the rows under
    ``OUTPUTS_KEY``."""
    rows = plan_rows(model, scaffold, features, cameras)
    return {"trajectory": navsim_trajectory(rows, rear_axle_to_lidar_m), OUTPUTS_KEY: rows}


def agent_stream_predictions(model: SparseDrivePlanner,
                             scaffold: Optional[MotionStageScaffold],
                             features: Dict[str, Tensor], cameras: Sequence[int],
                             streams: Sequence[Optional[RowStream]],
                             rear_axle_to_lidar_m: float = NUSCENES_REAR_AXLE_TO_LIDAR_M
                             ) -> Tuple[Dict[str, Any], List[RowStream]]:
    """The streaming ``forward``'s predictions (as `agent_predictions`'s) and the rows' new
    streams: one cycle per row on its current frame from its carried stream
    (`streaming.stream_cycles`)."""
    cycles, carried = stream_cycles(model, scaffold, features, cameras, streams)
    rows = [AgentRow(output, refined) for output, refined in cycles]
    return {"trajectory": navsim_trajectory(rows, rear_axle_to_lidar_m), OUTPUTS_KEY: rows}, \
        carried


def row_targets(targets: Dict[str, Tensor], command: Tensor, row: int, horizon_steps: int,
                map_points: int) -> Tuple[SparseDriveTargets, Targets]:
    """One row's ``SparseDriveTargets`` and planning ``Targets`` (B = 1) of batched agent
    targets (``agent_targets`` keys, B leading).

    Args:
        targets: the batch's targets.
        command: (B,) int64 the current frame's command index (an input in NAVSIM).
        row: the row.
        horizon_steps: T, the plan's steps (the trajectory target's P <= T steps are known).
        map_points: N, points per map element of the map head (the empty map's shape).
    """
    future = targets["ego_future_xy"][row]  # (P, 2) lidar origin, current lidar frame [m]
    P, T = int(future.shape[0]), horizon_steps
    if P > T:
        raise ValueError(f"ego_future_xy: {P} poses, the plan has only {T} steps")
    device = future.device
    positions = torch.cat([future, future[-1:].expand(T - P, 2)])  # (T, 2), last pose held
    increments = torch.diff(positions, dim=0, prepend=positions.new_zeros(1, 2))
    mask = torch.arange(T, device=device) < P
    one_hot = torch.nn.functional.one_hot(command[row], NUM_COMMANDS).to(torch.float32)
    keep = targets["box_mask"][row]
    size = targets["box_size"][row][keep][:, [1, 0, 2]]  # (width, length, h) -> (l, w, h)
    boxes = torch.cat([targets["box_center"][row][keep], size,
                       targets["box_yaw"][row][keep][:, None],
                       targets["box_velocity"][row][keep]], dim=-1)
    sparsedrive = SparseDriveTargets(
        boxes=boxes, labels=targets["box_label"][row][keep],
        agent_increments=targets["box_future_increments"][row][keep],
        agent_mask=targets["box_future_mask"][row][keep],
        map_orderings=future.new_zeros(0, 2 * (map_points - 1), map_points, 2),
        map_labels=torch.zeros(0, dtype=torch.int64, device=device),
        ego_increments=torch.where(mask[:, None], increments, torch.zeros_like(increments)),
        ego_mask=mask, command=one_hot,
        ego_status=future.new_zeros(EGO_STATUS_DIMS), map_classes_label=NO_MAP_LABEL)
    plan = Targets(ego_future_xy=positions[None], ego_future_increments=increments[None],
                   ego_future_mask=mask[None], command=one_hot[None],
                   agent_future_xy=future.new_zeros(1, 0, T, 2),
                   agent_future_mask=torch.zeros(1, 0, T, dtype=torch.bool, device=device))
    return sparsedrive, plan


def agent_loss(cfg: StableDriveConfig, features: Dict[str, Tensor],
               targets: Dict[str, Tensor], predictions: Dict[str, Any]) -> Tensor:
    """``compute_loss``: the mean over rows of our per-row training loss (module docstring)."""
    rows: Sequence[AgentRow] = predictions[OUTPUTS_KEY]
    command = features["command"][:, -1]  # (B,) the current frame's
    losses = []
    for index, row in enumerate(rows):
        sparsedrive, plan = row_targets(targets, command, index, cfg.model.horizon_steps,
                                        cfg.sparsedrive.map.num_sample)
        losses.append(sparsedrive_step_losses(row.output, row.refined, [sparsedrive], plan, cfg))
    return mean_losses(losses).total


def agent_targets(scene: Any, agent_steps: int, ego_from_lidar_: Optional[np.ndarray] = None,
                  max_boxes: int = DEFAULT_MAX_BOXES) -> Dict[str, Tensor]:
    """The agent's targets of a NAVSIM ``Scene``: `builders.scene_targets` plus the boxes'
    future motion over ``agent_steps`` steps (`builders.box_future_targets`)."""
    return {**scene_targets(scene, ego_from_lidar_, NAVSIM_NUM_POSES, max_boxes),
            **box_future_targets(scene, agent_steps, ego_from_lidar_, max_boxes)}


def agent_optimizers(module: nn.Module, cfg: StableDriveConfig) -> Dict[str, Any]:
    """``get_optimizers``: AdamW over ``module`` (its planner under ``model``) and the
    warm-up + cosine schedule over ``train.steps`` optimiser steps (Lightning's form)."""
    optimizer = build_sparsedrive_optimizer(module, cfg.optim.lr,
                                            cfg.perception.backbone_lr_mult,
                                            cfg.optim.weight_decay,
                                            (cfg.optim.betas[0], cfg.optim.betas[1]))
    scheduler = build_scheduler(optimizer, cfg.train.steps, cfg.optim)
    return {"optimizer": optimizer,
            "lr_scheduler": {"scheduler": scheduler, "interval": "step", "frequency": 1}}


def planner_weights(state_dict: Dict[str, Tensor]) -> Tuple[Dict[str, Tensor], Dict[str, Tensor]]:
    """The planner's and the scaffold's tensors of a NAVSIM Lightning checkpoint's
    ``state_dict`` (keys ``agent.model.*`` / ``agent.scaffold.*``), without the prefixes."""
    planner = {key[len("agent.model."):]: value for key, value in state_dict.items()
               if key.startswith("agent.model.")}
    scaffold = {key[len("agent.scaffold."):]: value for key, value in state_dict.items()
                if key.startswith("agent.scaffold.")}
    if not planner:
        raise ValueError("state_dict: no agent.model.* tensors (not a NAVSIM checkpoint of "
                         "StableDriveCameraAgent)")
    return planner, scaffold


def trained_weights(path: Union[str, Path]) -> Tuple[Dict[str, Tensor], Dict[str, Tensor], int]:
    """The planner's and scaffold's tensors and the step count of a checkpoint of this agent:
    NAVSIM's Lightning checkpoint (``state_dict``, ``global_step``) or a stabledrive one
    (``planner``, ``scaffold``, ``step``: an exported, retired or merged endpoint). Both are
    read with ``weights_only=True``."""
    record = torch.load(path, map_location="cpu", weights_only=True)
    if isinstance(record, dict) and "state_dict" in record:
        planner, scaffold = planner_weights(record["state_dict"])
        return planner, scaffold, int(record.get("global_step", 0))
    checkpoint = load_checkpoint(path)
    return dict(checkpoint["planner"]), dict(checkpoint.get("scaffold") or {}), \
        int(checkpoint["step"])


def export_checkpoint(lightning_checkpoint: Union[str, Path], out_path: Union[str, Path],
                      cfg: StableDriveConfig, stage: str,
                      extra: Optional[Dict[str, Any]] = None) -> Path:
    """Write the stabledrive checkpoint (config, stage, step, planner, scaffold) of a NAVSIM
    Lightning checkpoint of this agent: what ``stabledrive ckpt retire`` / ``ckpt merge`` read,
    so T1-off and the midpoint are built from NAVSIM-trained endpoints as on nuScenes.

    Args:
        lightning_checkpoint: the ``.ckpt`` NAVSIM's ``run_training.py`` wrote.
        out_path: the checkpoint to write.
        cfg: the agent's resolved config (``agent_config`` with the agent's arguments).
        stage: the stage it trained (``smm`` for T0, ``msts`` for T1, ...).
        extra: JSON-like notes (e.g. the agent's cameras) under ``extra["navsim"]``.
    """
    planner, scaffold, step = trained_weights(lightning_checkpoint)
    payload: Dict[str, Any] = {"config": to_dict(cfg), "stage": Stage(stage).value,
                               "step": step, "planner": planner,
                               "extra": {"navsim": {"source": str(lightning_checkpoint),
                                                    **(extra or {})}}}
    if scaffold:
        payload["scaffold"] = scaffold
    save_checkpoint(out_path, payload)
    return Path(out_path)


@functools.lru_cache(maxsize=None)
def _agent_class() -> type:
    try:
        from navsim.agents.abstract_agent import AbstractAgent
        from navsim.common.dataclasses import SensorConfig
        from navsim.planning.training.abstract_feature_target_builder import \
            AbstractTargetBuilder
        from nuplan.planning.simulation.trajectory.trajectory_sampling import \
            TrajectorySampling
    except ImportError as error:
        raise ImportError(f"{INSTALL_HINT} (import failed: {error})") from None
    feature_builder_class = builders.StableDriveFeatureBuilder

    class StableDriveTargets(AbstractTargetBuilder):
        """NAVSIM target builder of :func:`agent_targets`."""

        def __init__(self, agent_steps: int, ego_from_lidar_: np.ndarray,
                     max_boxes: int = DEFAULT_MAX_BOXES) -> None:
            super().__init__()
            self._agent_steps = agent_steps
            self._ego_from_lidar = ego_from_lidar_
            self._max_boxes = max_boxes

        def get_unique_name(self) -> str:
            return "stabledrive_camera_agent_targets"

        def compute_targets(self, scene: Any) -> Dict[str, Tensor]:
            return agent_targets(scene, self._agent_steps, self._ego_from_lidar,
                                 self._max_boxes)

    class StableDriveSampleIdentity(AbstractTargetBuilder):
        """NAVSIM target builder of each sample's log and time
        (:func:`stream_order.sample_identity_targets`; the stream order reads it)."""

        def get_unique_name(self) -> str:
            return IDENTITY_BUILDER_NAME

        def compute_targets(self, scene: Any) -> Dict[str, Tensor]:
            return sample_identity_targets(scene)

    class StableDriveCameraAgent(AbstractAgent):
        """NAVSIM training agent of the SparseDrive camera planner (module docstring).

        Args:
            preset, stage, overrides: the config (`agent_config`); stage ``msts`` adds the
                scaffold.
            cameras: the NAVSIM cameras loaded and read (on the mini log leave out ``cam_l2``
                and ``cam_r2``).
            num_history_frames: history frames loaded (NAVSIM's default 4, the current last).
            init_checkpoint: a stabledrive SparseDrive planner checkpoint to start from (its
                planner tensors; the memory's stay fresh where it has none).
            checkpoint_path: a checkpoint of this agent loaded by ``initialize``
                (evaluation): NAVSIM's Lightning one or a stabledrive one (an exported,
                retired or merged endpoint; `trained_weights`).
            rear_axle_to_lidar_m: the virtual lidar ahead of the rear axle [m].
            max_boxes: box targets per sample.
        """

        def __init__(self, preset: str = "sparsedrive-smoke", stage: str = Stage.SMM.value,
                     overrides: Sequence[str] = (), cameras: Sequence[str] = CAMERA_FIELDS,
                     num_history_frames: int = 4, init_checkpoint: Optional[str] = None,
                     checkpoint_path: Optional[str] = None,
                     rear_axle_to_lidar_m: float = NUSCENES_REAR_AXLE_TO_LIDAR_M,
                     max_boxes: int = DEFAULT_MAX_BOXES) -> None:
            sampling = TrajectorySampling(time_horizon=NAVSIM_NUM_POSES * NAVSIM_STEP_S,
                                          interval_length=NAVSIM_STEP_S)
            if "trajectory_sampling" in inspect.signature(AbstractAgent.__init__).parameters:
                super().__init__(trajectory_sampling=sampling, requires_scene=False)  # v2.x
            else:  # NAVSIM v1.x: AbstractAgent(requires_scene=False), 8 poses at 0.5 s fixed
                super().__init__(requires_scene=False)
            self._cameras = tuple(CAMERA_FIELDS[i] for i in camera_rows(cameras))
            self.cfg = agent_config(preset, stage, list(overrides), len(self._cameras))
            self._num_history_frames = num_history_frames
            self._checkpoint_path = checkpoint_path
            self._rear_axle_to_lidar_m = rear_axle_to_lidar_m
            self._ego_from_lidar = ego_from_lidar(rear_axle_to_lidar_m)
            self._max_boxes = max_boxes
            self.stage = Stage(stage)
            # Each training row's carried memory and instances (streaming forward); a plain
            # list, so never in the state_dict (a resumed run starts new streams).
            self.streams: List[Optional[RowStream]] = []
            torch.manual_seed(self.cfg.train.seed)
            self.model = SparseDrivePlanner(self.cfg.sparsedrive, self.cfg.model)
            self.scaffold = (MotionStageScaffold(self.cfg.scaffold, self.cfg.model.horizon_steps)
                             if Stage(stage) == Stage.MSTS else None)
            if init_checkpoint is not None:
                from stabledrive.training.loop import load_initial_weights

                checkpoint = load_checkpoint(init_checkpoint)
                load_initial_weights(self.model, checkpoint, self.cfg.model, init_checkpoint)
                if self.scaffold is not None and checkpoint.get("scaffold"):
                    self.scaffold.load_state_dict(checkpoint["scaffold"], strict=True)

        def name(self) -> str:
            return "stabledrive_camera"

        def initialize(self) -> None:
            if self._checkpoint_path is None:
                return
            planner, scaffold, _ = trained_weights(self._checkpoint_path)
            self.model.load_state_dict(planner, strict=True)
            if self.scaffold is not None and scaffold:
                self.scaffold.load_state_dict(scaffold, strict=True)

        def get_sensor_config(self) -> Any:
            return SensorConfig(**sensor_config_fields(self._num_history_frames, self._cameras))

        def get_feature_builders(self) -> List[Any]:
            return [feature_builder_class(self.cfg.perception.images, self._ego_from_lidar)]

        def get_target_builders(self) -> List[Any]:
            return [StableDriveTargets(self.cfg.sparsedrive.motion.agent_steps,
                                       self._ego_from_lidar, self._max_boxes),
                    StableDriveSampleIdentity()]

        def forward(self, features: Dict[str, Tensor]) -> Dict[str, Any]:
            cameras = camera_rows(self._cameras)
            if self.training and STREAM_RESET_KEY in features:
                streams = self.streams or [None] * int(features[STREAM_RESET_KEY].shape[0])
                predictions, carried = agent_stream_predictions(
                    self.model, self.scaffold, features, cameras, streams,
                    self._rear_axle_to_lidar_m)
                self.streams = list(carried)
                return predictions
            return agent_predictions(self.model, self.scaffold, features, cameras,
                                     self._rear_axle_to_lidar_m)

        def compute_loss(self, features: Dict[str, Tensor], targets: Dict[str, Tensor],
                         predictions: Dict[str, Any]) -> Tensor:
            return agent_loss(self.cfg, features, targets, predictions)

        def get_optimizers(self) -> Dict[str, Any]:
            return agent_optimizers(self, self.cfg)

        def get_training_callbacks(self) -> List[Any]:
            return []

        def export_checkpoint(self, lightning_checkpoint: Union[str, Path],
                              out_path: Union[str, Path]) -> Path:
            """:func:`export_checkpoint` with this agent's config, stage and cameras."""
            return export_checkpoint(lightning_checkpoint, out_path, self.cfg, self.stage.value,
                                     {"cameras": list(self._cameras),
                                      "rear_axle_to_lidar_m": self._rear_axle_to_lidar_m})

    return StableDriveCameraAgent


def __getattr__(name: str) -> Any:
    if name == "StableDriveCameraAgent":
        return _agent_class()
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")

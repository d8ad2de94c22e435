"""`StableDriveConfig`: the root config, one section per component, checked across sections."""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from typing import Any

from stabledrive.config.base import from_dict, to_dict
from stabledrive.config.data import DataConfig, DatasetConfig
from stabledrive.config.map_head import MapHeadConfig
from stabledrive.config.model import ModelConfig, ScaffoldConfig
from stabledrive.config.model import Perception
from stabledrive.config.perception import CameraArchitecture, PerceptionConfig
from stabledrive.config.sparsedrive import SparseDriveConfig, check_planner_sizes
from stabledrive.config.sparsedrive_train import SparseDriveTrainConfig
from stabledrive.config.protocol import EvalConfig, LTConfig, ReproduceConfig
from stabledrive.config.train import LossConfig, OptimConfig, TrainConfig


@dataclass(frozen=True)
class StableDriveConfig:
    """The root config: one per run, saved with every checkpoint and report."""

    data: DataConfig = field(default_factory=DataConfig)
    model: ModelConfig = field(default_factory=ModelConfig)
    scaffold: ScaffoldConfig = field(default_factory=ScaffoldConfig)
    loss: LossConfig = field(default_factory=LossConfig)
    optim: OptimConfig = field(default_factory=OptimConfig)
    train: TrainConfig = field(default_factory=TrainConfig)
    eval: EvalConfig = field(default_factory=EvalConfig)
    lt: LTConfig = field(default_factory=LTConfig)
    reproduce: ReproduceConfig = field(default_factory=ReproduceConfig)
    perception: PerceptionConfig = field(default_factory=PerceptionConfig)
    dataset: DatasetConfig = field(default_factory=DatasetConfig)
    # The SparseDrive-S camera model (``perception.architecture=sparsedrive``): the 6 s
    # stage-2 model at the paper's sizes unless a preset or an imported checkpoint says else.
    sparsedrive: SparseDriveConfig = field(default_factory=SparseDriveConfig.stage2_6s)
    sparsedrive_train: SparseDriveTrainConfig = field(default_factory=SparseDriveTrainConfig)

    def __post_init__(self) -> None:
        if self.model.horizon_steps != self.data.horizon_steps:
            raise ValueError(f"model.horizon_steps ({self.model.horizon_steps}) must equal "
                             f"data.horizon_steps ({self.data.horizon_steps}); override only "
                             f"data.horizon_steps and the model follows")
        if self.eval.horizon_steps > self.data.horizon_steps:
            raise ValueError(f"eval.horizon_steps ({self.eval.horizon_steps}) must be <= "
                             f"data.horizon_steps ({self.data.horizon_steps}); override only "
                             f"data.horizon_steps and the evaluation follows")
        if self.model.history_steps > self.data.history_steps:
            raise ValueError(f"model.history_steps ({self.model.history_steps}) must be <= "
                             f"data.history_steps ({self.data.history_steps})")
        if self.model.map_points_per_polyline != self.data.map_points_per_polyline:
            raise ValueError(
                f"model.map_points_per_polyline ({self.model.map_points_per_polyline}) must "
                f"equal data.map_points_per_polyline ({self.data.map_points_per_polyline})")
        if self.uses_sparsedrive:
            check_planner_sizes(self.sparsedrive, self.model)
            if self.model.ego_history_input:
                raise ValueError("model.ego_history_input=true is an ablation of the compact "
                                 "camera planner (perception.architecture=compact); the "
                                 "SparseDrive-S planner reads no pose history, as upstream")
        if self.scaffold.d_model != self.model.d_model:
            raise ValueError(f"scaffold.d_model ({self.scaffold.d_model}) must equal "
                             f"model.d_model ({self.model.d_model})")

    @property
    def uses_sparsedrive(self) -> bool:
        """The camera planner is SparseDrive-S (``perception.architecture=sparsedrive``)."""
        return (self.model.perception == Perception.CAMERA
                and self.perception.architecture == CameraArchitecture.SPARSEDRIVE)

    @property
    def evaluated_map_head(self) -> MapHeadConfig:
        """The map head the map AP scores: ``perception.map``, or for SparseDrive-S its head
        described in those terms (classes ped_crossing / divider / boundary, its points, the
        upstream protocol: no length filter, ``simplify(0.2)`` GT; the divider logit is
        scored against the lane dividers, as ``lane_divider``)."""
        if not self.uses_sparsedrive:
            return self.perception.map
        head = self.sparsedrive.map
        return MapHeadConfig(classes=("ped_crossing", "lane_divider", "road_boundary"),
                             directed_classes=(), num_instances=head.num_anchor,
                             num_temporal_instances=head.num_temp_instances,
                             num_points=head.num_sample, evaluation_protocol="upstream")

    def to_dict(self) -> dict[str, Any]:
        """The JSON form (`to_dict`), saved as ``config.json`` and in every checkpoint."""
        return to_dict(self)

    def to_json(self) -> str:
        """``to_dict`` as indented JSON with sorted keys."""
        return json.dumps(self.to_dict(), indent=2, sort_keys=True)

    @classmethod
    def from_dict(cls, values: dict[str, Any]) -> "StableDriveConfig":
        """Rebuild from ``to_dict`` output; absent fields (older files) take their defaults."""
        return from_dict(cls, values)

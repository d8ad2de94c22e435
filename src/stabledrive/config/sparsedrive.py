"""SparseDrive-S (swc-17/SparseDrive, ``projects/configs/sparsedrive_small_stage{1,2}.py``).

The numbers of the official R50 704 x 256 configs are the defaults; `SparseDriveConfig.stage1`
and `SparseDriveConfig.stage2` are the two official models, `SparseDriveConfig.reduced` the small
model of the golden-equality test (the repository's REDUCED.md for issue #24).
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

from stabledrive.config.base import check_positive
from stabledrive.config.model import ModelConfig
from stabledrive.config.sparsedrive_motion import (REDUCED_MOTION, SPARSEDRIVE_6S_MOTION,
                                                   MotionPlanningConfig)

# Seven fixed key points of a box, in units of its size (centre and the six face centres).
DETECTION_FIX_SCALE: tuple[tuple[float, ...], ...] = (
    (0.0, 0.0, 0.0), (0.45, 0.0, 0.0), (-0.45, 0.0, 0.0), (0.0, 0.45, 0.0),
    (0.0, -0.45, 0.0), (0.0, 0.0, 0.45), (0.0, 0.0, -0.45),
)


@dataclass(frozen=True)
class SparseDetectionConfig:
    """The 3D detection head (a Sparse4D head over box anchors).

    Attributes:
        num_anchor: box instances per frame (upstream 900).
        num_temp_instances: of them carried to the next frame (600; 0 = single frame).
        anchor_embed_dims: widths of the position / size / yaw / velocity embeddings, which are
            concatenated (their sum must equal the model's embed_dims).
        num_classes: detection classes (nuScenes' 10).
        num_learnable_pts: learned key points per box beside the fixed ones.
        fix_scale: fixed key points in units of the box size, (3,) each.
        num_output: (instance) detections kept after decoding (300).
        decouple_attn: query and position are concatenated (2 x embed_dims) inside attention.
        confidence_decay: a carried instance's confidence is max(decay x previous, current).
    """

    num_anchor: int = 900
    num_temp_instances: int = 600
    anchor_embed_dims: tuple[int, ...] = (128, 32, 32, 64)
    num_classes: int = 10
    num_learnable_pts: int = 6
    fix_scale: tuple[tuple[float, ...], ...] = DETECTION_FIX_SCALE
    num_output: int = 300
    decouple_attn: bool = True
    confidence_decay: float = 0.6

    def __post_init__(self) -> None:
        check_positive(self, "num_anchor", "num_classes", "num_output")
        if not 0 <= self.num_temp_instances < self.num_anchor:
            raise ValueError(f"SparseDetectionConfig.num_temp_instances "
                             f"({self.num_temp_instances}) must be in [0, num_anchor "
                             f"({self.num_anchor}))")
        if len(self.anchor_embed_dims) != 4:
            raise ValueError("SparseDetectionConfig.anchor_embed_dims must hold 4 widths "
                             f"(position, size, yaw, velocity), got {self.anchor_embed_dims}")
        if any(len(point) != 3 for point in self.fix_scale):
            raise ValueError("SparseDetectionConfig.fix_scale: every point needs 3 values")


@dataclass(frozen=True)
class SparseMapConfig:
    """The online map head (a Sparse4D head over polyline anchors).

    Attributes:
        num_anchor: polyline instances per frame (100).
        num_temp_instances: of them carried to the next frame (stage 1: 0, stage 2: 33).
        num_classes: map classes (ped_crossing, divider, boundary).
        num_sample: points per polyline.
        num_learnable_pts: learned BEV offsets per point and fixed height.
        fix_height: heights above the ground at which each point is sampled [m].
        ground_height: the ground's z in the lidar frame [m].
        decouple_attn: as for detection (False for the map head upstream).
        confidence_decay: as for detection.
    """

    num_anchor: int = 100
    num_temp_instances: int = 33
    num_classes: int = 3
    num_sample: int = 20
    num_learnable_pts: int = 3
    fix_height: tuple[float, ...] = (0.0, 0.5, -0.5, 1.0, -1.0)
    ground_height: float = -1.84023
    decouple_attn: bool = False
    confidence_decay: float = 0.6

    def __post_init__(self) -> None:
        check_positive(self, "num_anchor", "num_classes", "num_sample", "num_learnable_pts")
        if not 0 <= self.num_temp_instances < self.num_anchor:
            raise ValueError(f"SparseMapConfig.num_temp_instances ({self.num_temp_instances}) "
                             f"must be in [0, num_anchor ({self.num_anchor}))")
        if not self.fix_height:
            raise ValueError("SparseMapConfig.fix_height must not be empty")

    @property
    def num_keypoints(self) -> int:
        """Key points per polyline: points x heights x learned offsets."""
        return self.num_sample * len(self.fix_height) * self.num_learnable_pts


@dataclass(frozen=True)
class SparseDriveConfig:
    """SparseDrive-S: ResNet + FPN + depth branch, detection and map heads (+ motion/plan).

    Attributes:
        embed_dims: D, the FPN and instance width (256).
        num_groups: attention heads and aggregation weight groups (8).
        num_decoder: decoder layers of each head (6).
        num_single_frame_decoder: of them run before the temporal instances join (1).
        base_channels: ResNet-50 stem width (64; stage outputs 4, 8, 16, 32 x it).
        num_cams: cameras (6). num_levels: FPN levels used (4, strides 4 ... 32).
        num_depth_layers: FPN levels with a depth head (3; training-only auxiliary output).
        dropout: attention and FFN dropout. attn_drop: aggregation-weight dropout (camera-
            and point-wise) while training.
        max_time_interval: carried instances are merged only when |dt| <= this [s].
        default_time_interval: dt used when there is no (valid) previous frame [s].
        with_motion_plan: the model has the motion-planning head (stage 2).
        det, map: the two Sparse4D heads. motion: the motion-planning head (read only with
            ``with_motion_plan``).
    """

    embed_dims: int = 256
    num_groups: int = 8
    num_decoder: int = 6
    num_single_frame_decoder: int = 1
    base_channels: int = 64
    num_cams: int = 6
    num_levels: int = 4
    num_depth_layers: int = 3
    dropout: float = 0.1
    attn_drop: float = 0.15
    max_time_interval: float = 2.0
    default_time_interval: float = 0.5
    with_motion_plan: bool = True
    det: SparseDetectionConfig = field(default_factory=SparseDetectionConfig)
    map: SparseMapConfig = field(default_factory=SparseMapConfig)
    motion: MotionPlanningConfig = field(default_factory=MotionPlanningConfig)

    def __post_init__(self) -> None:
        check_positive(self, "embed_dims", "num_groups", "num_decoder", "base_channels",
                       "num_cams", "num_levels")
        if self.embed_dims % self.num_groups:
            raise ValueError(f"SparseDriveConfig.embed_dims ({self.embed_dims}) must be "
                             f"divisible by num_groups ({self.num_groups})")
        if sum(self.det.anchor_embed_dims) != self.embed_dims:
            raise ValueError(f"SparseDriveConfig.det.anchor_embed_dims "
                             f"{self.det.anchor_embed_dims} must sum to embed_dims "
                             f"({self.embed_dims})")
        if not 1 <= self.num_single_frame_decoder <= self.num_decoder:
            raise ValueError("SparseDriveConfig.num_single_frame_decoder must be in "
                             f"[1, num_decoder ({self.num_decoder})]")
        if self.num_levels != 4:
            raise ValueError("SparseDriveConfig.num_levels must be 4 (the FPN of ResNet-50's "
                             f"four stages), got {self.num_levels}")
        if not 0 <= self.num_depth_layers <= self.num_levels:
            raise ValueError("SparseDriveConfig.num_depth_layers must be in [0, num_levels]")
        if self.with_motion_plan and self.motion.embed_dims != self.embed_dims:
            raise ValueError(f"SparseDriveConfig.motion.embed_dims ({self.motion.embed_dims}) "
                             f"must equal embed_dims ({self.embed_dims})")
        if self.with_motion_plan and (self.motion.num_detections > self.det.num_anchor
                                      or self.motion.num_map_instances > self.map.num_anchor):
            raise ValueError(f"SparseDriveConfig.motion.num_detections "
                             f"({self.motion.num_detections}) and num_map_instances "
                             f"({self.motion.num_map_instances}) must be at most det.num_anchor "
                             f"({self.det.num_anchor}) and map.num_anchor "
                             f"({self.map.num_anchor}): the motion head attends to that many")
        if self.with_motion_plan and self.motion.num_agent_classes != self.det.num_classes:
            raise ValueError(f"SparseDriveConfig.motion.num_agent_classes "
                             f"({self.motion.num_agent_classes}) must equal det.num_classes "
                             f"({self.det.num_classes})")

    @classmethod
    def stage1(cls) -> SparseDriveConfig:
        """``sparsedrive_small_stage1.py``: perception only, single-frame map head."""
        return cls(with_motion_plan=False, map=SparseMapConfig(num_temp_instances=0))

    @classmethod
    def stage2(cls) -> SparseDriveConfig:
        """``sparsedrive_small_stage2.py``: perception + motion planning, temporal map."""
        return cls()

    @classmethod
    def stage2_6s(cls) -> SparseDriveConfig:
        """Stage 2 planning 6 s (12 steps; MomAD's variant of the same head)."""
        return cls(motion=SPARSEDRIVE_6S_MOTION)

    @classmethod
    def reduced(cls) -> SparseDriveConfig:
        """The golden-equality model (REDUCED.md): stage 2 at D = 32 with 4 groups, ResNet width
        8, 50 box and 20 polyline instances (30 and 7 carried), 30 detections kept."""
        stage2 = cls.stage2()
        return replace(
            stage2, embed_dims=32, num_groups=4, base_channels=8,
            det=replace(stage2.det, num_anchor=50, num_temp_instances=30,
                        anchor_embed_dims=(16, 4, 4, 8), num_output=30),
            map=replace(stage2.map, num_anchor=20, num_temp_instances=7),
            motion=REDUCED_MOTION,
        )

    @classmethod
    def smoke(cls) -> SparseDriveConfig:
        """The CPU smoke model (preset ``sparsedrive-smoke``, ours): the reduced sizes planning
        6 s (12 steps), 100 box instances (60 carried), no dropout (a few hundred batch-1 steps
        from random weights)."""
        reduced = cls.reduced()
        return replace(reduced, dropout=0.0, attn_drop=0.0,
                       det=replace(reduced.det, num_anchor=100, num_temp_instances=60,
                                   num_output=50),
                       motion=replace(reduced.motion, ego_steps=12, dropout=0.0))


def check_planner_sizes(sparsedrive: SparseDriveConfig, model: ModelConfig) -> None:
    """The planner fields of ``model`` must describe the motion-planning head of
    ``sparsedrive``: StableDrive's memory and scaffold read its plan queries, the protocol its
    plans and agent forecasts (``model.perception=camera`` with the ``sparsedrive``
    architecture).

    Raises:
        ValueError: naming both fields and their values.
    """
    if not sparsedrive.with_motion_plan:
        raise ValueError("sparsedrive.with_motion_plan must be true for the camera planner "
                         "(a stage-1 model has no plan queries)")
    motion = sparsedrive.motion
    pairs = (("model.d_model", model.d_model, "sparsedrive.embed_dims", sparsedrive.embed_dims),
             ("model.num_commands", model.num_commands, "sparsedrive.motion.num_commands",
              motion.num_commands),
             ("model.num_modes", model.num_modes, "sparsedrive.motion.ego_modes",
              motion.ego_modes),
             ("model.horizon_steps", model.horizon_steps, "sparsedrive.motion.ego_steps",
              motion.ego_steps),
             ("model.agent_modes", model.agent_modes, "sparsedrive.motion.agent_modes",
              motion.agent_modes))
    for ours, value, theirs, expected in pairs:
        if value != expected:
            raise ValueError(f"{ours} ({value}) must equal {theirs} ({expected}) for the "
                             "SparseDrive camera planner")
    if motion.agent_steps < model.horizon_steps:
        raise ValueError(f"sparsedrive.motion.agent_steps ({motion.agent_steps}) must be >= "
                         f"model.horizon_steps ({model.horizon_steps}): the protocol reads the "
                         "agents' forecasts over the plan's horizon")

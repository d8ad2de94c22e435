"""Every configuration dataclass of stabledrive, and the named presets.

Each module receives its own sub-config (``SceneEncoder(cfg.model)``), never the root. Configs
are frozen; cross-field checks live in ``__post_init__`` and name both fields. ``to_dict`` /
``from_dict`` give the JSON form saved beside every checkpoint and report; ``with_overrides``
applies typed ``section.field=value`` overrides from the command line and refuses unknown keys.
"""

from __future__ import annotations

import dataclasses
import enum
import json
from dataclasses import dataclass, field, fields, is_dataclass
from typing import Any, TypeVar, get_type_hints

T = TypeVar("T")


def _check_positive(obj: Any, *names: str) -> None:
    for name in names:
        value = getattr(obj, name)
        if not value > 0:
            raise ValueError(f"{type(obj).__name__}.{name} must be > 0 (got {value})")


class MemoryKind(str, enum.Enum):
    """Which cross-cycle memory a planner uses."""

    NONE = "none"  # no memory: the base planner
    SMM = "smm"  # Selective Momentum Memory (paper Eq. 2-6)
    MOMENTUM = "momentum"  # MomAD-style momentum (paper Eq. 1), trained weights


class PlanPrior(str, enum.Enum):
    """What the plan head's per-step increments are a residual over."""

    ANCHOR = "anchor"  # the slot's anchor increments
    VELOCITY = "velocity"  # the ego's last keyframe displacement (an input), repeated


class Perception(str, enum.Enum):
    """Where the planner's scene tokens come from."""

    ORACLE = "oracle"  # the current GT boxes, their past and the map polylines (the default)
    CAMERA = "camera"  # the camera front end: detections, online map, ego instance (SPEC §9)


class Precision(str, enum.Enum):
    """Mixed precision of the camera training steps (``train.amp``): perception and planner."""

    NONE = "none"  # float32 throughout
    BF16 = "bf16"  # bfloat16 autocast (CUDA, and CPU)
    FP16 = "fp16"  # float16 autocast with a gradient scaler (CUDA only)


class NormStyle(str, enum.Enum):
    """Where LayerNorm sits in the scene-interaction blocks."""

    PRE = "pre"
    POST = "post"


@dataclass(frozen=True)
class DataConfig:
    """How nuScenes samples become planning records (SPEC §2).

    Attributes:
        horizon_steps: future keyframes T (12 at 0.5 s = 6 s).
        history_steps: past keyframes Hh of ego and agent history (4 at 0.5 s = 2 s).
        step_s: nominal keyframe spacing [s].
        max_continuity_gap_s: a sample continues the previous one iff same scene and
            0 < dt <= this [s].
        command_threshold_m: |x| of the last future position beyond which the command is
            right (x >= t) or left (x <= -t) [m].
        map_chunk_length_m: polylines are cut into chunks of this arc length [m].
        map_points_per_polyline: each chunk is resampled to this many points N.
        map_radius_m: chunks whose nearest point is farther from the ego are dropped [m].
        max_cached_polylines: at most this many nearest chunks are stored per sample.
    """

    horizon_steps: int = 12
    history_steps: int = 4
    step_s: float = 0.5
    max_continuity_gap_s: float = 1.0
    command_threshold_m: float = 2.0
    map_chunk_length_m: float = 20.0
    map_points_per_polyline: int = 10
    map_radius_m: float = 60.0
    max_cached_polylines: int = 64

    def __post_init__(self) -> None:
        _check_positive(self, "horizon_steps", "history_steps", "step_s", "max_continuity_gap_s",
                        "map_chunk_length_m", "map_radius_m", "max_cached_polylines")
        if self.map_points_per_polyline < 2:
            raise ValueError("DataConfig.map_points_per_polyline must be >= 2 "
                             f"(got {self.map_points_per_polyline})")
        if self.max_continuity_gap_s < self.step_s:
            raise ValueError(
                f"DataConfig.max_continuity_gap_s ({self.max_continuity_gap_s}) must be >= "
                f"DataConfig.step_s ({self.step_s}), or no two keyframes are ever continuous")


@dataclass(frozen=True)
class MambaConfig:
    """Shape of a Mamba selective state-space block (names follow ``mamba_ssm.Mamba``)."""

    d_state: int = 16
    d_conv: int = 4
    expand: int = 2


@dataclass(frozen=True)
class ModelConfig:
    """The deployable planner (SPEC §3).

    Attributes:
        d_model: channel width D.
        num_heads: attention heads in the scene-interaction blocks.
        num_blocks: scene-interaction blocks.
        ffn_ratio: FFN hidden width / d_model.
        norm: pre- or post-norm blocks.
        dropout: dropout in attention/FFN (0 for deterministic small runs).
        num_commands: C (3: right, left, straight).
        num_modes: K plan modes per command.
        horizon_steps: T.
        history_steps: Hh ego/agent history steps the encoder reads.
        max_agents: nearest agents kept as keys.
        max_polylines: nearest polylines kept as keys.
        map_points_per_polyline: points per polyline (must match the data cache).
        num_agent_categories: size of the agent category vocabulary.
        agent_modes: forecast modes of the agent motion head.
        plan_prior: the plan head regresses increments as a residual over the slot's anchor, or
            over the ego's last keyframe displacement (constant velocity, from the history).
        memory: which cross-cycle memory the planner uses.
        history_frames: n cached cycles the memory reads (1, 2 or 4).
        memory_alpha_init: initial value of the learned SMM residual scale alpha_mem.
        mamba: the SMM Mamba block shape.
        ego_length_m, ego_width_m, ego_inflation: the swept ego box of collision-aware
            rescoring (4.08 x 1.73 m inflated by 1.1).
        rescoring_confidence: agents whose *detection* confidence is at or above this are
            obstacles of collision-aware rescoring (oracle perception: every valid agent).
        perception: ``oracle`` (scene tokens from the GT boxes and map, the default) or
            ``camera`` (from the camera front end's detections, map and ego instance).
    """

    d_model: int = 256
    num_heads: int = 8
    num_blocks: int = 3
    ffn_ratio: int = 4
    norm: NormStyle = NormStyle.PRE
    dropout: float = 0.0
    num_commands: int = 3
    num_modes: int = 6
    horizon_steps: int = 12
    history_steps: int = 4
    max_agents: int = 50
    max_polylines: int = 10
    map_points_per_polyline: int = 10
    num_agent_categories: int = 24
    agent_modes: int = 6
    plan_prior: PlanPrior = PlanPrior.ANCHOR
    memory: MemoryKind = MemoryKind.SMM
    history_frames: int = 1
    memory_alpha_init: float = 1e-3
    mamba: MambaConfig = field(default_factory=MambaConfig)
    ego_length_m: float = 4.08
    ego_width_m: float = 1.73
    ego_inflation: float = 1.1
    rescoring_confidence: float = 0.5
    perception: Perception = Perception.ORACLE

    def __post_init__(self) -> None:
        _check_positive(self, "d_model", "num_heads", "num_blocks", "num_commands", "num_modes",
                        "horizon_steps", "max_agents", "max_polylines", "agent_modes")
        if self.d_model % self.num_heads:
            raise ValueError(f"ModelConfig.d_model ({self.d_model}) must be divisible by "
                             f"ModelConfig.num_heads ({self.num_heads})")
        if self.history_frames not in (1, 2, 4):
            raise ValueError(f"ModelConfig.history_frames must be 1, 2 or 4 "
                             f"(got {self.history_frames})")
        if self.memory == MemoryKind.NONE and self.history_frames != 1:
            raise ValueError("ModelConfig.history_frames > 1 needs ModelConfig.memory != 'none'")


@dataclass(frozen=True)
class ScaffoldConfig:
    """The training-only Motion-Stage Training Scaffold (paper Algorithm 1)."""

    d_model: int = 256
    num_phases: int = 4
    mamba: MambaConfig = field(default_factory=MambaConfig)
    step_s: float = 0.5


@dataclass(frozen=True)
class LossConfig:
    """Loss weights and motion-stage thresholds (SPEC §4)."""

    cls_weight: float = 0.5
    focal_gamma: float = 2.0
    focal_alpha: float = 0.25
    reg_weight: float = 1.0
    agent_reg_weight: float = 0.2
    agent_cls_weight: float = 0.2
    phase_weight: float = 0.05
    far_weight: float = 0.10
    far_first_step: int = 8  # 1-based: steps 8..12
    long_weight: float = 0.10
    long_y_weight: float = 0.5
    long_vy_weight: float = 0.3
    long_ay_weight: float = 0.2
    stationary_speed_mps: float = 0.5
    accel_threshold_mps2: float = 0.5
    step_s: float = 0.5


@dataclass(frozen=True)
class OptimConfig:
    """AdamW with linear warm-up and cosine annealing (SPEC §4)."""

    lr: float = 1.5e-4
    weight_decay: float = 1e-3
    warmup_steps: int = 500
    min_lr_ratio: float = 1e-3
    grad_clip_norm: float = 25.0
    betas: tuple[float, float] = (0.9, 0.999)


@dataclass(frozen=True)
class TrainConfig:
    """One training run.

    Attributes:
        steps: optimiser updates.
        batch_size: rows per rank (0 when ``global_batch_size`` is set).
        global_batch_size: rows per update over all ranks (0: ``batch_size`` per rank); each
            rank then takes global_batch_size / world_size rows, which must divide evenly.
        segments_per_scene: contiguous segments each scene is cut into for sampling.
        seed: seed of weights, sampling and every random draw.
        log_every, checkpoint_every: cadence in steps.
        num_threads: CPU threads for torch (0 = torch's default).
        amp: mixed precision of the camera stages (perception and the camera planner;
            ``none``, ``bf16``, ``fp16`` = CUDA only): the forward pass under
            ``torch.autocast``, matching and losses in float32; the oracle planner trains in
            float32 only.
    """

    steps: int = 1000
    batch_size: int = 8
    global_batch_size: int = 0
    segments_per_scene: int = 2
    seed: int = 0
    log_every: int = 10
    checkpoint_every: int = 200
    # Small models on a shared 2-core CPU run several times faster on one thread than on two.
    num_threads: int = 0
    amp: Precision = Precision.NONE

    def __post_init__(self) -> None:
        for name in ("batch_size", "global_batch_size"):
            if getattr(self, name) < 0:
                raise ValueError(f"TrainConfig.{name} must be >= 0 (a batch size in rows), "
                                 f"got {getattr(self, name)}")
        if (self.batch_size > 0) == (self.global_batch_size > 0):
            raise ValueError(
                f"set exactly one of TrainConfig.batch_size (per rank, got {self.batch_size}) "
                f"and TrainConfig.global_batch_size (over all ranks, got "
                f"{self.global_batch_size}); the other must be 0")

    def rows_per_rank(self, world_size: int) -> int:
        """Batch rows each of ``world_size`` ranks trains on per update.

        Raises:
            ValueError: ``global_batch_size`` is not a multiple of ``world_size``.
        """
        if self.batch_size:
            return self.batch_size
        if self.global_batch_size % world_size:
            raise ValueError(
                f"train.global_batch_size={self.global_batch_size} does not divide over "
                f"{world_size} ranks; use a world size (torchrun --nproc_per_node) that divides "
                f"it, or set train.global_batch_size=0 and train.batch_size=ROWS_PER_RANK")
        return self.global_batch_size // world_size


@dataclass(frozen=True)
class EvalConfig:
    """The MomAD 6 s evaluation protocol (SPEC §5); ``horizon_steps`` 6 = SparseDrive's 3 s."""

    horizon_steps: int = 12
    ego_length_m: float = 4.084
    ego_width_m: float = 1.85
    forward_shift_m: float = 0.5
    stationary_threshold_m: float = 0.5
    min_lidar_points: int = 1


@dataclass(frozen=True)
class LTConfig:
    """LT-nuScenes curation thresholds (SPEC §6), paper values by default.

    Two fields are ours (the paper names no value): ``reversal_max_gap_s``, the longest
    cruising stretch allowed between the two sustained runs of an acceleration<->deceleration
    reversal [s]; ``stop_restart_min_s``, how long the new speed state of a stop or restart must
    hold within the horizon [s] (0.5 s = one step: the paper's unqualified stop/restart).
    """

    step_s: float = 0.5
    stationary_speed_mps: float = 0.5
    accel_threshold_mps2: float = 0.5
    sustained_s: float = 1.0
    turn_heading_deg: float = 15.0
    turn_min_displacement_m: float = 2.0
    lane_change_lateral_m: float = 1.5
    lane_change_min_forward_m: float = 5.0
    early_onset_s: tuple[float, float] = (0.5, 2.0)
    middle_onset_s: tuple[float, float] = (2.5, 3.5)
    far_onset_s: tuple[float, float] = (4.0, 6.0)
    reversal_max_gap_s: float = 0.5
    stop_restart_min_s: float = 0.5


@dataclass(frozen=True)
class ReproduceConfig:
    """Step budgets and scope of ``stabledrive reproduce`` (the full protocol, SPEC §4).

    Attributes:
        base_steps: optimiser steps of the base planner (no memory, from scratch).
        smm_init_steps: steps of the SMM initialisation theta_init, trained from the base; T0
            and T1 of every history length start from it (0 = the untrained initialisation,
            base weights plus a fresh memory: a shortcut the reports label as such).
        branch_steps: the matched budget B of every branch from theta_init / the base (SMM-only
            T0, SMM+MSTS T1, no-memory, momentum; per history length).
        cv_folds: scene-level cross-validation folds over all scenes (0 = none).
        cv_base_steps, cv_smm_init_steps, cv_branch_steps: the budgets inside each fold.
        alphas: the merge coefficients of the analysis-only alpha sweep (the deployed alpha
            stays ``midpoint_alpha``).
        midpoint_alpha: the fixed midpoint coefficient, decided before evaluation.
        train_split, eval_split: the main comparison's splits.
        cost_repeats: timed cycles per variant in the inference-cost report.
        bootstrap_resamples, bootstrap_seed: the paired scene bootstrap of the tables'
            differences (seeded, so reruns give the same intervals).
        perception_steps: camera planner only (``model.perception=camera``): steps of the
            perception stage (detector + map head) the camera base starts from (0 = the base
            trains its front end from scratch).
    """

    base_steps: int = 400
    smm_init_steps: int = 200
    branch_steps: int = 300
    cv_folds: int = 5
    cv_base_steps: int = 300
    cv_smm_init_steps: int = 100
    cv_branch_steps: int = 200
    alphas: tuple[float, ...] = (0.0, 0.25, 0.5, 0.75, 1.0)
    midpoint_alpha: float = 0.5
    train_split: str = "mini_train"
    eval_split: str = "mini_val"
    cost_repeats: int = 50
    bootstrap_resamples: int = 2000
    bootstrap_seed: int = 0
    perception_steps: int = 0

    def __post_init__(self) -> None:
        if not 0.0 <= self.midpoint_alpha <= 1.0:
            raise ValueError(f"ReproduceConfig.midpoint_alpha must be in [0, 1] "
                             f"(got {self.midpoint_alpha})")
        if self.cv_folds == 1 or self.cv_folds < 0:
            raise ValueError(f"ReproduceConfig.cv_folds must be 0 or >= 2 (got {self.cv_folds})")
        if self.smm_init_steps < 0 or self.cv_smm_init_steps < 0:
            raise ValueError("ReproduceConfig.smm_init_steps and cv_smm_init_steps must be >= 0 "
                             f"(got {self.smm_init_steps}, {self.cv_smm_init_steps})")
        if self.bootstrap_resamples < 1:
            raise ValueError(f"ReproduceConfig.bootstrap_resamples must be >= 1 "
                             f"(got {self.bootstrap_resamples})")
        if self.perception_steps < 0:
            raise ValueError(f"ReproduceConfig.perception_steps must be >= 0 "
                             f"(got {self.perception_steps})")


class BackboneKind(str, enum.Enum):
    """Which torchvision ResNet the camera backbone is."""

    RESNET18 = "resnet18"
    RESNET34 = "resnet34"
    RESNET50 = "resnet50"


class BackboneNorm(str, enum.Enum):
    """The ResNet's normalisation layers (``perception.backbone_norm``).

    ``frozen_bn``: batch norm with frozen statistics and affine terms (torchvision's
    ``FrozenBatchNorm2d``), right for pretrained weights, whose ImageNet statistics it keeps.
    ``group_norm``: trainable GroupNorm (32 groups), right for a random initialisation: frozen
    statistics of a fresh network are mean 0 / variance 1, i.e. no normalisation at all, and
    batch statistics of one sample's six correlated cameras are noise (He et al., "Rethinking
    ImageNet Pre-training", train detectors from scratch with GroupNorm). ``auto``: frozen_bn
    with pretrained weights (``imagenet`` or a file), group_norm with ``none``.
    """

    AUTO = "auto"
    FROZEN_BN = "frozen_bn"
    GROUP_NORM = "group_norm"


@dataclass(frozen=True)
class DetectorConfig:
    """The sparse temporal 3D detector (SPEC §9; Sparse4D/SparseDrive sizes by default).

    Attributes:
        num_anchors: N instances per cycle (the instance bank's k-means anchors).
        num_temporal_instances: k of them carried into the next cycle (0 = single frame).
        num_layers: decoder layers; the first is single-frame, the temporal instances join after
            it.
        num_heads: self-attention heads.
        num_groups: channel groups of the deformable aggregation weights.
        num_learned_points: keypoints predicted per anchor, besides the 7 fixed ones.
        ffn_ratio: FFN hidden width / D.
        dropout: attention/FFN dropout (0 keeps small CPU runs deterministic and comparable).
        confidence_decay: a carried instance's confidence is max(decay * previous, current).
        min_depth_m: keypoints at or below this camera depth are invisible [m].
        camera_embedding: the aggregation weights come from the query plus an embedding of each
            camera's projection, one head shared by the cameras (SparseDrive's
            ``use_camera_embed=True``); False: one weight head output per camera (Sparse4D v1).
    """

    num_anchors: int = 900
    num_temporal_instances: int = 600
    num_layers: int = 6
    num_heads: int = 8
    num_groups: int = 8
    num_learned_points: int = 6
    ffn_ratio: int = 4
    dropout: float = 0.1
    confidence_decay: float = 0.6
    min_depth_m: float = 0.1
    camera_embedding: bool = True

    def __post_init__(self) -> None:
        _check_positive(self, "num_anchors", "num_layers", "num_heads", "num_groups",
                        "ffn_ratio")
        if not 0 <= self.num_temporal_instances < self.num_anchors:
            raise ValueError(f"DetectorConfig.num_temporal_instances "
                             f"({self.num_temporal_instances}) must be in [0, "
                             f"DetectorConfig.num_anchors ({self.num_anchors}))")
        if self.num_learned_points < 0:
            raise ValueError(f"DetectorConfig.num_learned_points must be >= 0 "
                             f"(got {self.num_learned_points})")


@dataclass(frozen=True)
class DetectionLossConfig:
    """Matching costs and loss weights of the detector (SparseDrive's values by default).

    Attributes:
        match_class_weight, match_box_weight: Hungarian cost = class * focal cost + box * L1.
        match_box_terms: per-parameter weights of the L1 matching cost, in the box layout
            (x, y, z, log w, log l, log h, sin, cos, vx, vy).
        class_weight: weight of the focal classification loss.
        focal_alpha, focal_gamma: the focal loss (and focal matching cost).
        box_weight: weight of the L1 box loss on the decoded parameters.
        box_terms: per-parameter weights of the L1 box loss (box layout).
        quality_weight: weight of the centerness and yawness losses.
        heatmap_weight: weight of the training-only centre-heatmap loss of the perception
            stage (`models.perception.heatmap`; 0 = no heatmap head, SparseDrive's setting).
        heatmap_level: the FPN level that head reads (0 = stride 4).
    """

    match_class_weight: float = 2.0
    match_box_weight: float = 0.25
    match_box_terms: tuple[float, ...] = (2.0, 2.0, 2.0, 0.5, 0.5, 0.5, 0.0, 0.0, 0.0, 0.0)
    class_weight: float = 2.0
    focal_alpha: float = 0.25
    focal_gamma: float = 2.0
    box_weight: float = 0.25
    box_terms: tuple[float, ...] = (2.0, 2.0, 2.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0)
    quality_weight: float = 1.0
    heatmap_weight: float = 0.0
    heatmap_level: int = 1

    def __post_init__(self) -> None:
        if not self.heatmap_weight >= 0 or self.heatmap_level not in range(4):
            raise ValueError(f"DetectionLossConfig: heatmap_weight must be >= 0 and "
                             f"heatmap_level in 0..3 (got {self.heatmap_weight}, "
                             f"{self.heatmap_level})")
        for name in ("match_box_terms", "box_terms"):
            if len(getattr(self, name)) != 10:
                raise ValueError(f"DetectionLossConfig.{name} needs 10 weights (x, y, z, log w, "
                                 f"log l, log h, sin, cos, vx, vy), got {len(getattr(self, name))}")


@dataclass(frozen=True)
class CameraInputConfig:
    """The camera image pipeline (SPEC §9; SparseDrive's ``data_aug_conf`` and photometric
    distortion).

    Attributes:
        image_width, image_height: network input size [px] (704 x 256: 1600 x 900 resized by
            0.44 and the top 140 rows cropped).
        resize_range: training-time resize factor relative to the test-time one, drawn
            uniformly ((0.40 / 0.44, 0.47 / 0.44) = SparseDrive's absolute 0.40-0.47 at 704 px).
        rotation_range_deg: training-time image rotation, drawn uniformly [deg].
        flip: training-time left-right image flip with probability 1/2.
        photometric: training-time photometric distortion (each step with probability 1/2).
        brightness_delta: brightness shift range +- this on the 0-255 scale.
        contrast_range, saturation_range: multiplicative ranges.
        hue_delta_deg: hue shift range +- this [deg].
    """

    image_width: int = 704
    image_height: int = 256
    resize_range: tuple[float, float] = (0.40 / 0.44, 0.47 / 0.44)
    rotation_range_deg: tuple[float, float] = (-5.4, 5.4)
    flip: bool = True
    photometric: bool = True
    brightness_delta: float = 32.0
    contrast_range: tuple[float, float] = (0.5, 1.5)
    saturation_range: tuple[float, float] = (0.5, 1.5)
    hue_delta_deg: float = 18.0

    def __post_init__(self) -> None:
        _check_positive(self, "image_width", "image_height")
        for name in ("resize_range", "rotation_range_deg", "contrast_range", "saturation_range"):
            low, high = getattr(self, name)
            if not low <= high:
                raise ValueError(f"CameraInputConfig.{name} must be (low, high) with low <= high "
                                 f"(got {getattr(self, name)})")
        if not self.resize_range[0] > 0 or not self.contrast_range[0] >= 0 \
                or not self.saturation_range[0] >= 0:
            raise ValueError("CameraInputConfig.resize_range must be > 0 and contrast_range / "
                             "saturation_range >= 0")
        if not 0 <= self.hue_delta_deg <= 180 or not self.brightness_delta >= 0:
            raise ValueError(f"CameraInputConfig.hue_delta_deg must be in [0, 180] and "
                             f"brightness_delta >= 0 (got {self.hue_delta_deg}, "
                             f"{self.brightness_delta})")


@dataclass(frozen=True)
class MapHeadConfig:
    """The online map head (SPEC §9; SparseDrive's sizes by default, its 30 x 60 m BEV region).

    Attributes:
        classes: map element classes, names of ``MapSource`` kinds
            (``stabledrive.data.maps.POLYLINE_KINDS``); the label of a class is its position.
            The default is the bundled lane kinds; with a map-expansion source use e.g.
            ``lane_divider,road_boundary,ped_crossing``.
        directed_classes: classes whose point order means something (a lane centreline runs in
            the traffic direction); every other class matches a polyline and its reverse alike.
        num_instances: M polyline queries per cycle.
        num_temporal_instances: K of them carried into the next cycle (0 = single frame).
        num_points: N points per polyline.
        num_layers: decoder layers (the carried instances join after the first).
        num_heads: self-attention heads. num_groups: aggregation weight groups.
        ffn_ratio: FFN hidden width / D. dropout: attention/FFN dropout.
        keypoint_heights_m: each point is sampled at these heights above the ground [m].
        num_learned_offsets: learned BEV offsets per point and height (keypoints per query =
            N * heights * offsets).
        ground_height_m: the ground's z in the lidar frame [m] (the lidar is ~1.84 m up).
        roi_m: (x, y) extent of the BEV region, centred on the lidar origin [m].
        confidence_decay: a carried instance's confidence is max(decay * previous, current).
        min_depth_m: keypoints at or below this camera depth are invisible [m].
    """

    classes: tuple[str, ...] = ("lane", "lane_connector", "lane_divider", "road_divider",
                                "road_boundary")
    directed_classes: tuple[str, ...] = ("lane", "lane_connector")
    num_instances: int = 100
    num_temporal_instances: int = 33
    num_points: int = 20
    num_layers: int = 6
    num_heads: int = 8
    num_groups: int = 8
    ffn_ratio: int = 4
    dropout: float = 0.1
    keypoint_heights_m: tuple[float, ...] = (0.0, 0.5, -0.5, 1.0, -1.0)
    num_learned_offsets: int = 3
    ground_height_m: float = -1.84
    roi_m: tuple[float, float] = (30.0, 60.0)
    confidence_decay: float = 0.6
    min_depth_m: float = 0.1

    def __post_init__(self) -> None:
        _check_positive(self, "num_instances", "num_layers", "num_heads", "num_groups",
                        "ffn_ratio", "num_learned_offsets")
        if not self.classes or len(set(self.classes)) != len(self.classes):
            raise ValueError(f"MapHeadConfig.classes must be distinct and non-empty "
                             f"(got {self.classes})")
        unknown = sorted(set(self.directed_classes) - set(self.classes))
        if unknown:
            raise ValueError(f"MapHeadConfig.directed_classes {unknown} are not in "
                             f"MapHeadConfig.classes {self.classes}")
        if not 0 <= self.num_temporal_instances < self.num_instances:
            raise ValueError(f"MapHeadConfig.num_temporal_instances "
                             f"({self.num_temporal_instances}) must be in [0, "
                             f"MapHeadConfig.num_instances ({self.num_instances}))")
        if self.num_points < 2 or not self.keypoint_heights_m:
            raise ValueError("MapHeadConfig.num_points must be >= 2 and keypoint_heights_m "
                             "non-empty")
        if len(self.roi_m) != 2 or min(self.roi_m) <= 0:
            raise ValueError(f"MapHeadConfig.roi_m must be two positive extents (got "
                             f"{self.roi_m})")

    @property
    def num_keypoints(self) -> int:
        """Keypoints per query: N points x heights x learned offsets."""
        return self.num_points * len(self.keypoint_heights_m) * self.num_learned_offsets


@dataclass(frozen=True)
class MapLossConfig:
    """Matching costs and loss weights of the map head (SparseDrive's values by default).

    Attributes:
        match_class_weight, match_points_weight: Hungarian cost = class * focal cost + points *
            mean per-point L1 of ROI-normalised coordinates (minimised over equivalent orders).
        class_weight: weight of the focal classification loss.
        points_weight: weight of the L1 points loss (same normalisation).
        focal_alpha, focal_gamma: the focal loss (and focal matching cost).
    """

    match_class_weight: float = 1.0
    match_points_weight: float = 10.0
    class_weight: float = 1.0
    points_weight: float = 10.0
    focal_alpha: float = 0.25
    focal_gamma: float = 2.0


@dataclass(frozen=True)
class PerceptionConfig:
    """The camera front end (SPEC §9): backbone, neck, detector and their training.

    Attributes:
        backbone: the torchvision ResNet (``--set perception.backbone=resnet50``).
        backbone_weights: ``none``, ``imagenet`` (torchvision's weights enum) or the path of a
            local ResNet state dict.
        backbone_norm: the ResNet's normalisation (`BackboneNorm`; ``resolved_backbone_norm``
            is what ``auto`` means for ``backbone_weights``).
        backbone_lr_mult: the ResNet's learning rate / ``optim.lr`` (the paper: 0.1).
        d_model: D, the FPN and instance width.
        detector: the sparse detector.
        loss: its matching and losses.
        images: the camera image pipeline (sizes, train-time augmentation).
        map: the online map head. map_loss: its matching and losses.
    """

    backbone: BackboneKind = BackboneKind.RESNET50
    backbone_weights: str = "imagenet"
    backbone_norm: BackboneNorm = BackboneNorm.AUTO
    backbone_lr_mult: float = 0.1
    d_model: int = 256
    detector: DetectorConfig = field(default_factory=DetectorConfig)
    loss: DetectionLossConfig = field(default_factory=DetectionLossConfig)
    images: CameraInputConfig = field(default_factory=CameraInputConfig)
    map: MapHeadConfig = field(default_factory=MapHeadConfig)
    map_loss: MapLossConfig = field(default_factory=MapLossConfig)

    def __post_init__(self) -> None:
        _check_positive(self, "d_model")
        if not self.backbone_lr_mult >= 0:
            raise ValueError(f"PerceptionConfig.backbone_lr_mult must be >= 0 "
                             f"(got {self.backbone_lr_mult})")
        if self.d_model % self.detector.num_heads or self.d_model % self.detector.num_groups:
            raise ValueError(f"PerceptionConfig.d_model ({self.d_model}) must be divisible by "
                             f"perception.detector.num_heads ({self.detector.num_heads}) and "
                             f"perception.detector.num_groups ({self.detector.num_groups})")

    @property
    def resolved_backbone_norm(self) -> BackboneNorm:
        """``backbone_norm`` with ``auto`` decided by ``backbone_weights`` (`BackboneNorm`)."""
        if self.backbone_norm != BackboneNorm.AUTO:
            return self.backbone_norm
        if self.backbone_weights == "none":
            return BackboneNorm.GROUP_NORM
        return BackboneNorm.FROZEN_BN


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
        if self.scaffold.d_model != self.model.d_model:
            raise ValueError(f"scaffold.d_model ({self.scaffold.d_model}) must equal "
                             f"model.d_model ({self.model.d_model})")

    def to_dict(self) -> dict[str, Any]:
        return to_dict(self)

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), indent=2, sort_keys=True)

    @classmethod
    def from_dict(cls, values: dict[str, Any]) -> "StableDriveConfig":
        return from_dict(cls, values)


# ---------------------------------------------------------------------------------------------
# Presets
# ---------------------------------------------------------------------------------------------

#: Full nuScenes trainval on GPUs (torchrun). From the paper (implementation details): 11,720
#: updates per branch (T0, T1; also MomAD† and the no-memory planner here), a total batch of 24
#: (4 GPUs x 6; per rank = 24 / world size), AdamW lr 1.5e-4, weight decay 1e-3, 500 linear
#: warm-up updates, cosine annealing, gradient clipping at L2 norm 25. Ours (the paper gives no
#: number): the base planner's 23,440 updates (the paper starts from a SparseDrive stage-2
#: checkpoint instead), the SMM initialisation's 5,860, the cosine floor min_lr_ratio 1e-3
#: (SparseDrive's), 4 segments per scene, the checkpoint cadence.
NUSCENES_FULL = StableDriveConfig(
    optim=OptimConfig(lr=1.5e-4, weight_decay=1e-3, warmup_steps=500, grad_clip_norm=25.0),
    train=TrainConfig(steps=11_720, batch_size=0, global_batch_size=24, segments_per_scene=4,
                      checkpoint_every=1000),
    reproduce=ReproduceConfig(base_steps=23_440, smm_init_steps=5_860, branch_steps=11_720,
                              cv_folds=0, train_split="train", eval_split="val",
                              cost_repeats=200),
)

#: A small model for the bundled 10-scene data on a 2-core CPU (all budgets ours).
#: The velocity prior because, on 8 training scenes, the anchor-residual head overfits (mini_val
#: L2 10.1 m against 7.1 m after a 1000-step base; docs/decisions.md). The cross-validation
#: budgets are smaller than the main fold's so that the full history study (three SMM pipelines
#: per fold) keeps the whole run near a quarter of an hour on 2 cores.
MINI_CPU = StableDriveConfig(
    model=ModelConfig(d_model=64, num_heads=4, num_blocks=2, ffn_ratio=2, max_agents=32,
                      plan_prior=PlanPrior.VELOCITY),
    scaffold=ScaffoldConfig(d_model=64),
    optim=OptimConfig(lr=1e-3, warmup_steps=50),
    train=TrainConfig(steps=300, batch_size=8, segments_per_scene=4, log_every=10,
                      checkpoint_every=100, num_threads=1),
    reproduce=ReproduceConfig(base_steps=1000, smm_init_steps=200, branch_steps=600,
                              cv_base_steps=600, cv_smm_init_steps=100, cv_branch_steps=300),
)

#: The camera front end on a CPU with the bundled real images (scene-0916, scene-0061 k0):
#: ResNet-18 at 352 x 128 from random weights (nothing can be downloaded there), so with
#: trainable GroupNorm (``backbone_norm`` auto), a small detector, no augmentation. The backbone
#: trains at the full learning rate: the paper's x 0.1 protects pretrained ImageNet features,
#: which a random initialisation does not have. lr 3e-3 (not the paper's 1.5e-4 at batch 24):
#: a few hundred batch-1 CPU steps must move the box regression by metres; on one real frame
#: 40 steps bring the loss to 0.63 / 0.39 / 0.29 of its start at lr 1e-3 / 3e-3 / 1e-2.
CAMERA_SMOKE = dataclasses.replace(
    MINI_CPU,
    perception=PerceptionConfig(
        backbone=BackboneKind.RESNET18, backbone_weights="none", backbone_lr_mult=1.0,
        d_model=64,
        detector=DetectorConfig(num_anchors=200, num_temporal_instances=60, num_layers=2,
                                num_heads=4, num_groups=4, num_learned_points=2, ffn_ratio=2,
                                dropout=0.0),
        # 40 polyline queries (12 carried), 2 layers, one keypoint height and one learned
        # offset per point: the default head (100 queries, 6 layers, 300 keypoints each, as
        # SparseDrive's) would dominate a CPU step.
        map=MapHeadConfig(num_instances=40, num_temporal_instances=12, num_layers=2,
                          num_heads=4, num_groups=4, ffn_ratio=2, dropout=0.0,
                          keypoint_heights_m=(0.0,), num_learned_offsets=1),
        images=CameraInputConfig(image_width=352, image_height=128, resize_range=(1.0, 1.0),
                                 rotation_range_deg=(0.0, 0.0), flip=False, photometric=False)),
    optim=OptimConfig(lr=3e-3, warmup_steps=20, grad_clip_norm=10.0),
    train=TrainConfig(steps=250, batch_size=1, segments_per_scene=2, log_every=10,
                      checkpoint_every=50, num_threads=1),
    # ``reproduce --preset camera-smoke`` (the camera planner): the protocol's stages at smoke
    # budgets on the scenes whose every frame has images (scene-0916 here, so train = eval
    # frames): perception 200 steps, base 100, SMM-init 20, every branch 60, the main pipeline
    # only (no history study), no cross-validation, 5 timed cost cycles. All budgets ours.
    reproduce=ReproduceConfig(perception_steps=200, base_steps=100, smm_init_steps=20,
                              branch_steps=60, cv_folds=0, cost_repeats=5),
)

#: The perception learning check (``train --stage perception --preset camera-learn``): the
#: camera-smoke front end at 192 x 64 with 900 anchors, single frame (no carried instances),
#: the training-only centre-heatmap head, 150 steps at batch 4 on 2 threads (~3 min on an
#: idle 2-core CPU). Batch 4 because a batch-1 row plays ~20 consecutive, nearly identical
#: frames of one segment before the next: on the 41 scene-0916 frames, 600 samples at batch 4
#: reached mAP 0.27 where 1,000 samples at batch 1 reached 0.065 (README). All values ours.
CAMERA_LEARN = dataclasses.replace(
    CAMERA_SMOKE,
    perception=dataclasses.replace(
        CAMERA_SMOKE.perception,
        detector=dataclasses.replace(CAMERA_SMOKE.perception.detector, num_anchors=900,
                                     num_temporal_instances=0),
        loss=dataclasses.replace(CAMERA_SMOKE.perception.loss, heatmap_weight=1.0),
        images=dataclasses.replace(CAMERA_SMOKE.perception.images, image_width=192,
                                   image_height=64)),
    optim=dataclasses.replace(CAMERA_SMOKE.optim, warmup_steps=50),
    train=dataclasses.replace(CAMERA_SMOKE.train, steps=150, batch_size=4, segments_per_scene=4,
                              num_threads=2),
)

#: The paper's camera system (SPEC §9): ResNet-50 (ImageNet), 704 x 256, the full detector,
#: batch 24 over 4 GPUs (6 per rank), AdamW 1.5e-4, wd 1e-3, 500 warm-up steps, cosine, clip 25.
NUSCENES_FULL_CAMERA = dataclasses.replace(
    NUSCENES_FULL,
    optim=OptimConfig(lr=1.5e-4, weight_decay=1e-3, warmup_steps=500, grad_clip_norm=25.0),
    train=TrainConfig(steps=11_720, batch_size=6, segments_per_scene=4, checkpoint_every=1000),
)

PRESETS: dict[str, StableDriveConfig] = {
    "mini-cpu": MINI_CPU, "nuscenes-full": NUSCENES_FULL, "camera-smoke": CAMERA_SMOKE,
    "camera-learn": CAMERA_LEARN, "nuscenes-full-camera": NUSCENES_FULL_CAMERA,
}


def get_preset(name: str) -> StableDriveConfig:
    """The named preset; a clear error lists the known names."""
    try:
        return PRESETS[name]
    except KeyError:
        raise ValueError(f"unknown preset {name!r}; known presets: {sorted(PRESETS)}") from None


# ---------------------------------------------------------------------------------------------
# Generic dict conversion and typed overrides
# ---------------------------------------------------------------------------------------------


def to_dict(obj: Any) -> Any:
    """A dataclass tree as JSON primitives (enums by value, tuples as lists)."""
    if is_dataclass(obj):
        return {f.name: to_dict(getattr(obj, f.name)) for f in fields(obj)}
    if isinstance(obj, enum.Enum):
        return obj.value
    if isinstance(obj, (tuple, list)):
        return [to_dict(v) for v in obj]
    return obj


def from_dict(cls: type[T], values: dict[str, Any], path: str = "") -> T:
    """Rebuild dataclass ``cls`` from ``to_dict`` output; unknown keys are an error."""
    if not isinstance(values, dict):
        raise ValueError(f"config{path or ''}: expected a mapping, got {type(values).__name__}")
    hints = get_type_hints(cls)
    known = {f.name for f in fields(cls)}  # type: ignore[arg-type]
    unknown = sorted(set(values) - known)
    if unknown:
        raise ValueError(f"config{path}: unknown keys {unknown}; known: {sorted(known)}")
    kwargs = {}
    for name, value in values.items():
        kwargs[name] = _coerce(hints[name], value, f"{path}.{name}")
    return cls(**kwargs)


def _coerce(hint: Any, value: Any, path: str) -> Any:
    if isinstance(hint, type) and is_dataclass(hint):
        return from_dict(hint, value, path)
    if isinstance(hint, type) and issubclass(hint, enum.Enum):
        try:
            return hint(value)
        except ValueError:
            raise ValueError(f"config{path}: {value!r} is not one of "
                             f"{[m.value for m in hint]}") from None
    origin = getattr(hint, "__origin__", None)
    if origin is tuple:
        if not isinstance(value, (list, tuple)):
            raise ValueError(f"config{path}: expected a list, got {value!r}")
        args = hint.__args__
        return tuple(_coerce(args[0], v, path) for v in value)
    if hint is float and isinstance(value, int) and not isinstance(value, bool):
        return float(value)
    if hint in (int, float, str, bool) and not isinstance(value, hint):
        raise ValueError(f"config{path}: expected {hint.__name__}, got {value!r}")
    if hint is int and isinstance(value, bool):
        raise ValueError(f"config{path}: expected int, got {value!r}")
    return value


def with_overrides(cfg: StableDriveConfig, overrides: list[str]) -> StableDriveConfig:
    """Apply ``section.field=value`` overrides (values parsed as JSON, else as strings).

    Example: ``["model.d_model=128", "train.steps=50", "model.memory=momentum"]``.
    ``data.horizon_steps`` carries ``model.horizon_steps`` and ``eval.horizon_steps`` with it
    unless they are overridden too (``data.horizon_steps=6`` gives a 3 s planner and protocol).
    """
    values = cfg.to_dict()
    keys = [item.partition("=")[0].strip() for item in overrides]
    for item in overrides:
        key, sep, raw = item.partition("=")
        if not sep:
            raise ValueError(f"override {item!r}: expected section.field=value")
        parts = key.strip().split(".")
        node = values
        for depth, part in enumerate(parts):
            if not isinstance(node, dict) or part not in node:
                where = ".".join(parts[:depth]) or "the root config"
                known = sorted(node) if isinstance(node, dict) else []
                raise ValueError(f"override {item!r}: {part!r} is not a field of {where}; "
                                 f"known: {known}")
            if depth == len(parts) - 1:
                try:
                    node[part] = json.loads(raw)
                except json.JSONDecodeError:
                    node[part] = raw
            else:
                node = node[part]
    if "data.horizon_steps" in keys:
        for follower in ("model", "eval"):
            if f"{follower}.horizon_steps" not in keys:
                values[follower]["horizon_steps"] = values["data"]["horizon_steps"]
    return StableDriveConfig.from_dict(values)


def replace(cfg: T, **changes: Any) -> T:
    """``dataclasses.replace`` re-exported so callers need not import dataclasses."""
    return dataclasses.replace(cfg, **changes)  # type: ignore[type-var]

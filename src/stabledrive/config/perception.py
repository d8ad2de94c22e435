"""The camera front end (SPEC §9): backbone, detector, image pipeline, `PerceptionConfig`."""

from __future__ import annotations

import enum
from dataclasses import dataclass, field

from stabledrive.config.base import check_positive
from stabledrive.config.map_head import MapHeadConfig, MapLossConfig


class CameraArchitecture(str, enum.Enum):
    """Which camera model ``model.perception=camera`` builds."""

    # Ours: the compact front end (models/perception) feeding the oracle planner's heads.
    COMPACT = "compact"
    # SparseDrive-S module for module (models/sparsedrive; sizes in the root config's
    # ``sparsedrive`` section), the planning memory on its plan queries; official
    # checkpoints load through ``ckpt import --from sparsedrive``.
    SPARSEDRIVE = "sparsedrive"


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
        check_positive(self, "num_anchors", "num_layers", "num_heads", "num_groups",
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
        check_positive(self, "image_width", "image_height")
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
        architecture: ``compact`` (every field above) or ``sparsedrive`` (the root config's
            ``sparsedrive`` section instead; ``images`` still sets the image pipeline).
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
    architecture: CameraArchitecture = CameraArchitecture.COMPACT

    def __post_init__(self) -> None:
        check_positive(self, "d_model")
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


"""Losses, the optimiser and one training run (SPEC §4)."""

from __future__ import annotations

import enum
from dataclasses import dataclass


class Precision(str, enum.Enum):
    """Mixed precision of the camera training steps (``train.amp``): perception and planner."""

    NONE = "none"  # float32 throughout
    BF16 = "bf16"  # bfloat16 autocast (CUDA, and CPU)
    FP16 = "fp16"  # float16 autocast with a gradient scaler (CUDA only)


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


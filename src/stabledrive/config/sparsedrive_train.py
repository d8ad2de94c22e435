"""Training-only settings of the SparseDrive camera model: GridMask and the losses.

Field defaults are upstream's (``projects/configs/sparsedrive_small_stage2.py``:
``use_grid_mask=True``; ``models/sparsedrive.py``: ``GridMask(True, True, rotate=1,
offset=False, ratio=0.5, mode=1, prob=0.7)``).
"""

from __future__ import annotations

from dataclasses import dataclass, field

from stabledrive.config.base import check_positive
from stabledrive.config.sparsedrive_losses import SparseDriveLossConfig


@dataclass(frozen=True)
class GridMaskConfig:
    """GridMask augmentation of the training images (``training.sparsedrive.grid_mask``).

    Attributes:
        enabled: apply it at all [use_grid_mask].
        probability: chance that a batch is masked [prob].
        use_rows, use_columns: stripe along the rows / the columns [use_h, use_w].
        rotate: the grid is rotated by a whole number of degrees drawn from [0, rotate)
            (1: never rotated) [rotate].
        offset: fill the masked pixels with uniform noise in [-1, 1) instead of 0 [offset].
        ratio: stripe width over the grid period [ratio].
        mode: 0 zeroes the stripes; 1 keeps the stripes and zeroes the cells between them
            [mode].
    """

    enabled: bool = True
    probability: float = 0.7
    use_rows: bool = True
    use_columns: bool = True
    rotate: int = 1
    offset: bool = False
    ratio: float = 0.5
    mode: int = 1

    def __post_init__(self) -> None:
        check_positive(self, "rotate", "ratio")
        if not 0.0 <= self.probability <= 1.0:
            raise ValueError(f"GridMaskConfig.probability ({self.probability}) must be in "
                             "[0, 1]")
        if self.ratio > 1.0:
            raise ValueError(f"GridMaskConfig.ratio ({self.ratio}) must be in (0, 1]")
        if self.mode not in (0, 1):
            raise ValueError(f"GridMaskConfig.mode ({self.mode}) must be 0 (zero the "
                             "stripes) or 1 (zero the cells between them)")


@dataclass(frozen=True)
class SparseDriveTrainConfig:
    """How the SparseDrive planner trains (``perception.architecture=sparsedrive``; the
    root config's ``sparsedrive_train`` section).

    Attributes:
        grid_mask: the image augmentation (drawn per step from ``train.seed`` and the step, so
            a resumed run masks as an uninterrupted one).
        loss: upstream's loss weights and matching (detection, map, motion, planning).
    """

    grid_mask: GridMaskConfig = field(default_factory=GridMaskConfig)
    loss: SparseDriveLossConfig = field(default_factory=SparseDriveLossConfig)

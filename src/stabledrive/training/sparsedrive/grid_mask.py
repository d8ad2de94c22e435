"""GridMask: the training-only image augmentation of SparseDrive (upstream ``GridMask``).

With probability ``probability`` a batch is masked by one grid shared by every image, camera
and channel of the batch (upstream masks the flattened (B Ncam C, H, W) stack with one mask).
The grid is drawn on a canvas 1.5 times the image's size: a period d uniform in [2, H - 1]
(upstream draws it from the height alone), stripes of width l = clamp(round(d ratio), 1, d - 1)
starting at a row and a column offset uniform in [0, d), optionally rotated by a whole number
of degrees, then the image-sized centre is cut out. Every draw comes from the caller's
``torch.Generator``, so a masked batch is a function of the generator's state.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from stabledrive.config.sparsedrive_train import GridMaskConfig

__all__ = ["GridMask", "grid_mask", "grid_pattern"]

#: The canvas is this many times the image's size, so a rotated grid still covers the image.
_CANVAS_SCALE = 1.5


def _striped(length: int, period: int, stripe: int, start: int) -> Tensor:
    """(length,) bool: the positions covered by stripes of width ``stripe`` starting at
    ``start + period i`` for i < length // period (cut at the end)."""
    position = torch.arange(length) - start
    return (position >= 0) & (position % period < stripe) & (position // period < length // period)


def _rotated(mask: Tensor, degrees: int) -> Tensor:
    """(h, w) float mask rotated counter-clockwise about its centre (nearest pixel, 0 outside),
    as PIL's ``Image.rotate`` turns it (pixel rounding at boundaries may differ)."""
    if degrees == 0:
        return mask
    angle = math.radians(degrees)
    height, width = mask.shape
    theta = torch.tensor([[math.cos(angle), -math.sin(angle) * height / width, 0.0],
                          [math.sin(angle) * width / height, math.cos(angle), 0.0]])
    grid = F.affine_grid(theta[None], [1, 1, height, width], align_corners=False)
    return F.grid_sample(mask[None, None], grid, mode="nearest", padding_mode="zeros",
                         align_corners=False)[0, 0]


def grid_pattern(height: int, width: int, period: int, stripe: int, start_row: int,
                 start_column: int, degrees: int, cfg: GridMaskConfig) -> Tensor:
    """The (height, width) float32 multiplier of one draw: 1 where the image is kept, 0 where
    it is masked (before ``cfg.offset`` noise).

    Args:
        height, width: the image's size [pixels].
        period, stripe: the grid's period d and stripe width l [pixels of the canvas].
        start_row, start_column: the first stripe's offset on the canvas [pixels].
        degrees: counter-clockwise rotation of the grid.
    """
    canvas_height, canvas_width = int(_CANVAS_SCALE * height), int(_CANVAS_SCALE * width)
    rows = _striped(canvas_height, period, stripe, start_row) if cfg.use_rows \
        else torch.zeros(canvas_height, dtype=torch.bool)
    columns = _striped(canvas_width, period, stripe, start_column) if cfg.use_columns \
        else torch.zeros(canvas_width, dtype=torch.bool)
    stripes_zeroed = (~(rows[:, None] | columns[None, :])).float()  # (hh, ww) mode 0
    stripes_zeroed = _rotated(stripes_zeroed, degrees)
    top, left = (canvas_height - height) // 2, (canvas_width - width) // 2
    kept = stripes_zeroed[top:top + height, left:left + width]
    return 1.0 - kept if cfg.mode == 1 else kept


def _draw(low: int, high: int, generator: torch.Generator) -> int:
    """A whole number uniform in [low, high)."""
    return int(torch.randint(low, high, (1,), generator=generator,
                             device=generator.device).item())


def grid_mask(images: Tensor, cfg: GridMaskConfig, generator: torch.Generator) -> Tensor:
    """One batch of images with GridMask applied (or unchanged, with probability
    1 - ``cfg.probability`` or when ``cfg.enabled`` is False).

    Args:
        images: (B, Ncam, 3, H, W) normalised images, H > 2.
        cfg: the mask's settings.
        generator: the source of every random draw (a CPU generator, or one on the images'
            device).

    Returns:
        (B, Ncam, 3, H, W) the masked images (a new tensor; the input is not changed).
    """
    if images.dim() != 5:
        raise ValueError(f"grid_mask: images must be (B, Ncam, 3, H, W), got "
                         f"{tuple(images.shape)}")
    height, width = images.shape[-2:]
    if height <= 2:
        raise ValueError(f"grid_mask: image height {height} must be > 2 (the grid period is "
                         "drawn from [2, H - 1])")
    if not cfg.enabled:
        return images
    chance = float(torch.rand((), generator=generator, device=generator.device))
    if not chance < cfg.probability:
        return images
    period = _draw(2, height, generator)
    stripe = min(max(int(period * cfg.ratio + 0.5), 1), period - 1)
    start_row, start_column = _draw(0, period, generator), _draw(0, period, generator)
    degrees = _draw(0, cfg.rotate, generator)
    mask = grid_pattern(height, width, period, stripe, start_row, start_column, degrees,
                        cfg).to(images)
    if not cfg.offset:
        return images * mask
    noise = 2.0 * (torch.rand((height, width), generator=generator,
                              device=generator.device).to(images) - 0.5)
    return images * mask + noise * (1.0 - mask)


class GridMask(nn.Module):
    """``grid_mask`` in training mode, the identity in eval mode (no parameters).

    ``forward(images, generator)``: (B, Ncam, 3, H, W) -> (B, Ncam, 3, H, W).
    """

    def __init__(self, cfg: GridMaskConfig) -> None:
        super().__init__()
        self.cfg = cfg

    def forward(self, images: Tensor, generator: torch.Generator) -> Tensor:
        if not self.training:
            return images
        return grid_mask(images, self.cfg, generator)

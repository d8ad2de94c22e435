"""GridMask: shapes, one mask for the whole batch, determinism, probability 0 and eval mode are
the identity, the stripe rule against a plain loop, and the masked fraction's expectation."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from stabledrive.config.sparsedrive_train import GridMaskConfig
from stabledrive.training.sparsedrive.grid_mask import GridMask, grid_mask, grid_pattern

ALWAYS = GridMaskConfig(probability=1.0)


def seeded(seed: int) -> torch.Generator:
    return torch.Generator().manual_seed(seed)


def loop_pattern(height: int, width: int, period: int, stripe: int, start_row: int,
                 start_column: int, use_rows: bool, use_columns: bool, mode: int) -> np.ndarray:
    """Upstream's rule written as its loops: zero stripes on a 1.5x canvas, cut the centre."""
    canvas_h, canvas_w = int(1.5 * height), int(1.5 * width)
    canvas = np.ones((canvas_h, canvas_w), np.float32)
    if use_rows:
        for i in range(canvas_h // period):
            begin = period * i + start_row
            canvas[begin:min(begin + stripe, canvas_h), :] = 0
    if use_columns:
        for i in range(canvas_w // period):
            begin = period * i + start_column
            canvas[:, begin:min(begin + stripe, canvas_w)] = 0
    top, left = (canvas_h - height) // 2, (canvas_w - width) // 2
    cut = canvas[top:top + height, left:left + width]
    return 1 - cut if mode == 1 else cut


@pytest.mark.parametrize(("period", "stripe", "start_row", "start_column", "rows", "mode"),
                         [(5, 3, 0, 4, True, 1), (7, 2, 6, 1, True, 0), (13, 6, 3, 12, False, 1),
                          (2, 1, 1, 0, True, 1), (13, 7, 0, 2, True, 0)])
def test_the_pattern_is_upstreams_stripe_rule(period: int, stripe: int, start_row: int,
                                              start_column: int, rows: bool, mode: int) -> None:
    cfg = GridMaskConfig(use_rows=rows, mode=mode)
    ours = grid_pattern(16, 44, period, stripe, start_row, start_column, 0, cfg)
    expected = loop_pattern(16, 44, period, stripe, start_row, start_column, rows, True, mode)
    np.testing.assert_array_equal(ours.numpy(), expected)


def test_one_mask_for_every_image_camera_and_channel() -> None:
    images = torch.ones(2, 6, 3, 16, 44)
    out = grid_mask(images, ALWAYS, seeded(0))
    assert out.shape == images.shape and set(out.unique().tolist()) == {0.0, 1.0}
    assert (out == out[0, 0, 0]).all()
    assert (images == 1).all()  # the input is not changed


def test_the_same_generator_state_gives_the_same_mask() -> None:
    images = torch.randn(1, 2, 3, 32, 88, generator=seeded(5))
    first, second = grid_mask(images, ALWAYS, seeded(3)), grid_mask(images, ALWAYS, seeded(3))
    assert torch.equal(first, second)
    others = [grid_mask(images, ALWAYS, seeded(seed)) for seed in range(4, 8)]
    assert not all(torch.equal(first, other) for other in others)


def test_probability_zero_disabled_and_eval_mode_are_the_identity() -> None:
    images = torch.randn(2, 6, 3, 16, 44, generator=seeded(1))
    for seed in range(20):
        assert torch.equal(grid_mask(images, GridMaskConfig(probability=0.0), seeded(seed)),
                           images)
        assert torch.equal(grid_mask(images, dataclasses.replace(ALWAYS, enabled=False),
                                     seeded(seed)), images)
    module = GridMask(ALWAYS).eval()
    assert torch.equal(module(images, seeded(0)), images)
    assert not torch.equal(module.train()(images, seeded(0)), images)


def test_the_batch_share_masked_is_the_probability() -> None:
    images = torch.ones(1, 1, 1, 16, 44)
    generator = seeded(11)
    masked = [bool((grid_mask(images, GridMaskConfig(), generator) == 0).any())
              for _ in range(1000)]
    assert abs(np.mean(masked) - 0.7) < 0.05


def expected_zeroed_share(height: int, width: int, ratio: float) -> float:
    """Mode 1's expected zeroed share over the draws: the cells between stripes, a row share
    times a column share (independent starts), averaged over the period's uniform draw."""
    total = []
    for period in range(2, height):
        stripe = min(max(int(period * ratio + 0.5), 1), period - 1)
        row_share = np.mean([loop_pattern(height, width, period, stripe, start, 0, True, False,
                                          0)[:, 0].mean() for start in range(period)])
        column_share = np.mean([loop_pattern(height, width, period, stripe, 0, start, False,
                                             True, 0)[0].mean() for start in range(period)])
        total.append(row_share * column_share)
    return float(np.mean(total))


def test_the_masked_share_is_the_ratios_expectation() -> None:
    height, width = 16, 44
    expected = expected_zeroed_share(height, width, ALWAYS.ratio)
    assert abs(expected - (1 - ALWAYS.ratio) ** 2) < 0.05  # about a quarter at ratio 0.5
    images = torch.ones(1, 1, 1, height, width)
    generator = seeded(2)
    shares = [float((grid_mask(images, ALWAYS, generator) == 0).float().mean())
              for _ in range(1500)]
    assert abs(np.mean(shares) - expected) < 0.01


def test_offset_fills_the_masked_pixels_with_noise() -> None:
    images = torch.full((1, 2, 3, 16, 44), 5.0)
    out = grid_mask(images, dataclasses.replace(ALWAYS, offset=True), seeded(0))
    kept = out == 5.0
    assert kept.any() and (~kept).any()
    assert ((out[~kept] >= -1.0) & (out[~kept] < 1.0)).all()


def test_a_quarter_turn_of_a_square_grid_is_rot90() -> None:
    cfg = GridMaskConfig(use_rows=False, mode=0)
    upright = grid_pattern(20, 20, 6, 2, 1, 4, 0, cfg)
    turned = grid_pattern(20, 20, 6, 2, 1, 4, 90, cfg)
    assert torch.equal(turned, torch.rot90(upright, 1, (0, 1)))


def test_bad_settings_and_inputs_are_refused() -> None:
    with pytest.raises(ValueError, match="GridMaskConfig.mode"):
        GridMaskConfig(mode=2)
    with pytest.raises(ValueError, match="GridMaskConfig.probability"):
        GridMaskConfig(probability=1.5)
    with pytest.raises(ValueError, match=r"\(B, Ncam, 3, H, W\)"):
        grid_mask(torch.ones(3, 16, 44), ALWAYS, seeded(0))

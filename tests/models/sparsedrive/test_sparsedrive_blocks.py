"""The SparseDrive pieces against independent computations and hand-worked answers."""

from __future__ import annotations

import math

import pytest
import torch

from stabledrive.models.sparsedrive.aggregation import (project_points, sample_points,
                                                        sample_points_reference)
from stabledrive.models.sparsedrive.blocks import AsymmetricFFN, MultiheadFlashAttention
from stabledrive.models.sparsedrive.detection_blocks import (SparseBox3DKeyPointsGenerator,
                                                             SparseBox3DRefinementModule)
from stabledrive.models.sparsedrive.instance_bank import InstanceBank, InstanceBankState
from stabledrive.models.sparsedrive.map_blocks import SparsePoint3DKeyPointsGenerator


def test_grid_sampling_equals_a_per_point_bilinear_loop() -> None:
    generator = torch.Generator().manual_seed(0)
    maps = [torch.randn(1, 2, 3, 3, 5, generator=generator),
            torch.randn(1, 2, 3, 2, 4, generator=generator)]
    # Points inside, on the border and outside the image (outside neighbours read zero).
    points = torch.rand(1, 2, 4, 5, 2, generator=generator) * 1.4 - 0.2
    fast = sample_points(maps, points)
    assert fast.shape == (1, 4, 2, 2, 5, 3)
    torch.testing.assert_close(fast, sample_points_reference(maps, points), rtol=1e-5,
                               atol=1e-6)


def test_projection_divides_by_depth_and_image_size() -> None:
    projection = torch.eye(4).repeat(1, 1, 1, 1)  # (B=1, Ncam=1, 4, 4): u = x / z, v = y / z
    points = torch.tensor([[[[2.0, 1.0, 4.0], [1.0, 1.0, -1.0]]]])  # (1, 1, 2, 3)
    out = project_points(points, projection, torch.tensor([[[2.0, 0.5]]]))
    # Behind the camera the depth is clamped at 1e-5 (kept, not masked, as upstream).
    torch.testing.assert_close(out[0, 0, 0], torch.tensor([[0.25, 0.5], [5e4, 2e5]]))


def test_attention_equals_softmax_of_scaled_products_with_the_residual() -> None:
    torch.manual_seed(0)
    layer = MultiheadFlashAttention(8, 2).eval()
    query, pos = torch.randn(1, 3, 8), torch.randn(1, 3, 8)
    key, key_pos, value = torch.randn(1, 4, 8), torch.randn(1, 4, 8), torch.randn(1, 4, 8)
    w_q, w_k, w_v = layer.attn.in_proj_weight.chunk(3)
    b_q, b_k, b_v = layer.attn.in_proj_bias.chunk(3)

    def expected(q_in: torch.Tensor, k_in: torch.Tensor, v_in: torch.Tensor) -> torch.Tensor:
        q = (q_in @ w_q.T + b_q).reshape(1, -1, 2, 4).transpose(1, 2)
        k = (k_in @ w_k.T + b_k).reshape(1, -1, 2, 4).transpose(1, 2)
        v = (v_in @ w_v.T + b_v).reshape(1, -1, 2, 4).transpose(1, 2)
        heads = torch.softmax(q @ k.transpose(-1, -2) / 2.0, dim=-1) @ v
        return layer.attn.out_proj(heads.transpose(1, 2).reshape(1, -1, 8))

    with torch.no_grad():
        cross = layer(query, key, value, query_pos=pos, key_pos=key_pos)
        torch.testing.assert_close(cross, query + expected(query + pos, key + key_pos, value))
        # Self attention: the key is the query, and the value the query without position.
        own = layer(query, query_pos=pos)
        torch.testing.assert_close(own, query + expected(query + pos, query + pos, query))
        # Masked keys (True) get no weight: the same as attending to the kept keys only.
        ignore = torch.tensor([[False, True, False, True]])
        masked = layer(query, key, value, query_pos=pos, key_pos=key_pos,
                       key_padding_mask=ignore)
        kept = [0, 2]
        torch.testing.assert_close(masked, query + expected(
            query + pos, (key + key_pos)[:, kept], value[:, kept]))


def test_asymmetric_ffn_takes_its_identity_after_the_pre_norm() -> None:
    torch.manual_seed(0)
    ffn = AsymmetricFFN(in_channels=6, embed_dims=3, feedforward_channels=12).eval()
    x = torch.randn(2, 6) * 3 + 1
    normed = torch.nn.functional.layer_norm(x, (6,), ffn.pre_norm.weight, ffn.pre_norm.bias)
    first, second = ffn.layers[0][0], ffn.layers[1]  # type: ignore[index]
    assert isinstance(first, torch.nn.Linear) and isinstance(second, torch.nn.Linear)
    assert isinstance(ffn.identity_fc, torch.nn.Linear)
    hidden = torch.relu(normed @ first.weight.T + first.bias)
    expected = normed @ ffn.identity_fc.weight.T + ffn.identity_fc.bias + (
        hidden @ second.weight.T + second.bias)
    with torch.no_grad():
        torch.testing.assert_close(ffn(x), expected)


def box(x: float, y: float, yaw: float, size: float = 2.0, velocity: float = 0.0
        ) -> torch.Tensor:
    """A (11,) anchor at (x, y, 0), cube of ``size`` m, moving ``velocity`` m/s along x."""
    log = math.log(size)
    return torch.tensor([x, y, 0.0, log, log, log, math.sin(yaw), math.cos(yaw),
                         velocity, 0.0, 0.0])


def test_box_key_points_are_the_rotated_fixed_scales() -> None:
    generator = SparseBox3DKeyPointsGenerator(4, 0, ((0.0, 0.0, 0.0), (0.45, 0.0, 0.0),
                                                     (0.0, 0.0, -0.45)))
    points = generator(box(10.0, 5.0, math.pi / 2)[None, None])
    # Size 2 m: 0.45 x 2 = 0.9 m along the box's x, which yaw 90 deg turns into +y.
    torch.testing.assert_close(points[0, 0], torch.tensor(
        [[10.0, 5.0, 0.0], [10.0, 5.9, 0.0], [10.0, 5.0, -0.9]]), atol=1e-6, rtol=0)


def test_box_anchor_projection_moves_back_by_velocity_then_transforms() -> None:
    anchor = box(1.0, 0.0, 0.0, velocity=2.0)[None, None]
    # current <- previous: rotate 90 deg about z, then shift by (0, 3).
    transform = torch.tensor([[[0.0, -1.0, 0.0, 0.0], [1.0, 0.0, 0.0, 3.0],
                               [0.0, 0.0, 1.0, 0.0], [0.0, 0.0, 0.0, 1.0]]])
    # time_interval = previous - current = -0.5 s: the box moved 2 m/s x 0.5 s = 1 m along x.
    out = SparseBox3DKeyPointsGenerator.anchor_projection(anchor, transform,
                                                          torch.tensor([-0.5]))[0, 0]
    torch.testing.assert_close(out[:3], torch.tensor([0.0, 5.0, 0.0]))  # (2, 0) -> (0, 2) + 3
    torch.testing.assert_close(out[6:8], torch.tensor([1.0, 0.0]), atol=1e-6, rtol=0)  # yaw 90
    torch.testing.assert_close(out[8:], torch.tensor([0.0, 2.0, 0.0]))


def test_box_refinement_divides_the_velocity_output_by_dt() -> None:
    refine = SparseBox3DRefinementModule(4, 2).eval()
    last = refine.layers[-2]
    assert isinstance(last, torch.nn.Linear)
    with torch.no_grad():
        last.weight.zero_()
        last.bias.copy_(torch.arange(11.0))
    anchor = box(1.0, 2.0, 0.0, velocity=1.0)[None, None]
    out, _, _ = refine(torch.zeros(1, 1, 4), anchor, torch.zeros(1, 1, 4), torch.tensor([0.5]))
    torch.testing.assert_close(out[0, 0, :8], anchor[0, 0, :8] + torch.arange(8.0))
    torch.testing.assert_close(out[0, 0, 8:], torch.tensor([8.0, 9.0, 10.0]) / 0.5
                               + torch.tensor([1.0, 0.0, 0.0]))


def test_map_key_points_offsets_at_fixed_heights_above_ground() -> None:
    generator = SparsePoint3DKeyPointsGenerator(3, num_sample=2, num_learnable_pts=1,
                                                fix_height=(0.0, 1.0), ground_height=-2.0)
    with torch.no_grad():
        generator.learnable_fc.weight.zero_()
        generator.learnable_fc.bias.copy_(torch.tensor([0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7,
                                                        0.8]))
    anchor = torch.tensor([[[1.0, 2.0, 3.0, 4.0]]])  # points (1, 2), (3, 4)
    points = generator(anchor, torch.zeros(1, 1, 3))[0, 0]
    torch.testing.assert_close(points, torch.tensor(
        [[1.1, 2.2, -2.0], [1.3, 2.4, -1.0], [3.5, 4.6, -2.0], [3.7, 4.8, -1.0]]))


def make_bank() -> InstanceBank:
    bank = InstanceBank(num_anchor=4, embed_dims=1, anchor_dims=11,
                        anchor_handler=SparseBox3DKeyPointsGenerator(1), num_temp_instances=2,
                        confidence_decay=0.6, max_time_interval=2.0,
                        default_time_interval=0.5, feature_grad=False)
    return bank


def previous_state(timestamp: float) -> InstanceBankState:
    return InstanceBankState(
        feature=torch.tensor([[[10.0], [11.0]]]),
        anchor=torch.stack([box(5.0, 0.0, 0.0), box(6.0, 0.0, 0.0)])[None],
        confidence=torch.tensor([[0.99, 0.7]]), timestamp=torch.tensor([timestamp],
                                                                      dtype=torch.float64),
        global_from_lidar=torch.eye(4, dtype=torch.float64)[None],
        instance_id=torch.tensor([[3, 4, -1, -1]]), next_id=5)


@pytest.mark.parametrize("gap_s, merged", [(0.5, True), (2.5, False)])
def test_carried_instances_replace_the_least_confident_within_two_seconds(
        gap_s: float, merged: bool) -> None:
    bank = make_bank()
    now = torch.tensor([100.0 + gap_s], dtype=torch.float64)
    carried, dt = bank.carry(previous_state(100.0), now, torch.eye(4, dtype=torch.float64)[None])
    assert carried is not None and carried.mask.tolist() == [merged]
    torch.testing.assert_close(dt, torch.tensor([gap_s if merged else 0.5]))
    feature = torch.tensor([[[0.0], [1.0], [2.0], [3.0]]])
    anchor = torch.stack([box(float(i), 0.0, 0.0) for i in range(4)])[None]
    logits = torch.tensor([[[0.1], [3.0], [0.2], [-2.0]]])
    new_feature, new_anchor = bank.update(feature, anchor, logits, carried)
    expected = [10.0, 11.0, 1.0, 2.0] if merged else [0.0, 1.0, 2.0, 3.0]
    assert new_feature[0, :, 0].tolist() == expected
    ids, next_id = bank.assign_instance_id(logits, carried)
    assert ids.tolist() == ([[3, 4, 5, 6]] if merged else [[0 + 5, 1 + 5, 2 + 5, 3 + 5]])
    assert next_id == (7 if merged else 9)
    state = bank.cache(new_feature, new_anchor, logits, carried, now,
                       torch.eye(4, dtype=torch.float64)[None], ids, next_id)
    assert state is not None
    # Slots 0, 1 keep max(0.6 x previous, current); a gap > 2 s zeroed the previous ones.
    # (Merged, slot 0's decayed 0.594 beats its current 0.525 and is carried on.)
    slot_confidence = torch.maximum(torch.tensor([0.99, 0.7]) * (0.6 if merged else 0.0),
                                    torch.sigmoid(logits[0, :2, 0]))
    all_confidence = torch.cat([slot_confidence, torch.sigmoid(logits[0, 2:, 0])])
    torch.testing.assert_close(state.confidence[0], all_confidence.topk(2).values)
    assert state.instance_id is not None
    assert state.instance_id[0, 2:].tolist() == [-1, -1]

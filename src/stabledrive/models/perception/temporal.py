"""Temporal instance propagation: carry the top-K detections of one cycle into the next.

One cycle of the detector with state (all functions pure; the state is a `PerceptionState`):

    valid = propagation_validity(state, scene_ids, timestamps_us, reset)   # (B,) continuity
    carried = carry_instances(state, lidar2global, timestamps_us, valid)    # into this frame
    ... decoder layer 0 on the bank's anchors; then K slots are the carried instances ...
    new_state = write_state(final, carried_confidence, valid, ...)         # top-K, detached

Ego-motion compensation: a carried box is first moved by its own velocity over dt in the
previous lidar frame (where it was estimated), then mapped into the current lidar frame by
``current_from_previous = inv(lidar2global_current) @ lidar2global_previous`` (float64): centre
by the full rigid transform, heading and velocity by its rotation. A static world box thus keeps
its global position exactly (up to float32 rounding of the stored centre).

The continuity rule is the planner memory's (SPEC §2): same scene, 0 < dt <= max gap, no reset.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from stabledrive.models.perception.instance_bank import COS, SIN, VX, VY, X, Z
from stabledrive.models.perception.state import Detections, PerceptionState

__all__ = ["CarriedInstances", "carry_instances", "compensate_boxes", "current_from_previous",
           "propagation_validity", "write_state"]


def propagation_validity(state: PerceptionState, scene_ids: Tensor, timestamps_us: Tensor,
                         reset: Tensor, max_gap_s: float) -> Tensor:
    """(B,) bool: the state holds this row's continuous previous cycle.

    valid = state.valid & same scene & 0 < dt <= max_gap_s & ~reset, dt = timestamp minus the
    state's (so repeated or out-of-order timestamps start afresh).
    """
    if state.valid.shape[0] != scene_ids.shape[0]:
        raise ValueError(f"PerceptionState has {state.valid.shape[0]} rows, the batch has "
                         f"{scene_ids.shape[0]}")
    dt_us = timestamps_us - state.timestamps_us  # (B,) int64
    return (state.valid & (state.scene_ids == scene_ids) & (dt_us > 0)
            & (dt_us <= round(max_gap_s * 1e6)) & ~reset)


def current_from_previous(current_lidar2global: Tensor, previous_lidar2global: Tensor) -> Tensor:
    """(B, 4, 4) float64 transform of previous-lidar-frame points into the current lidar frame."""
    return torch.linalg.solve(current_lidar2global.double(), previous_lidar2global.double())


def compensate_boxes(boxes: Tensor, current_from_previous: Tensor, dt_s: Tensor) -> Tensor:
    """Boxes of the previous lidar frame, moved by their velocity over dt, in the current frame.

    Args:
        boxes: (B, K, 10) box parameters in the previous lidar frame.
        current_from_previous: (B, 4, 4) see `current_from_previous`.
        dt_s: (B,) time from the previous cycle to this one [s].

    Returns:
        (B, K, 10) in the current lidar frame (sizes unchanged), dtype of ``boxes``.
    """
    transform = current_from_previous.double()
    rotation, translation = transform[:, None, :3, :3], transform[:, None, :3, 3]
    rotation_xy = transform[:, None, :2, :2]
    data = boxes.double()
    velocity = data[..., VX:VY + 1]  # (B, K, 2)
    centre = data[..., X:Z + 1].clone()
    centre[..., :2] = centre[..., :2] + velocity * dt_s.double()[:, None, None]
    centre = (rotation @ centre[..., None]).squeeze(-1) + translation
    heading = (rotation_xy @ data[..., [COS, SIN], None]).squeeze(-1)  # (cos, sin) rotated
    velocity = (rotation_xy @ velocity[..., None]).squeeze(-1)
    out = data.clone()
    out[..., X:Z + 1] = centre
    out[..., COS], out[..., SIN] = heading[..., 0], heading[..., 1]
    out[..., VX:VY + 1] = velocity
    return out.to(boxes.dtype)


@dataclass(frozen=True)
class CarriedInstances:
    """The previous cycle's instances in the current frame.

    Attributes:
        features: (B, K, D) detached features. boxes: (B, K, 10) compensated boxes.
        confidence: (B, K) their confidence. valid: (B,) the row uses them.
    """

    features: Tensor
    boxes: Tensor
    confidence: Tensor
    valid: Tensor


def carry_instances(state: PerceptionState, lidar2global: Tensor, timestamps_us: Tensor,
                    valid: Tensor) -> CarriedInstances:
    """The state's instances compensated into the current frame (rows not ``valid`` zeroed).

    Args:
        state: the previous cycle's `PerceptionState`.
        lidar2global: (B, 4, 4) float64 the current lidar pose.
        timestamps_us: (B,) int64 the current timestamps.
        valid: (B,) bool from `propagation_validity`.
    """
    dt_s = (timestamps_us - state.timestamps_us).double() * 1e-6
    dt_s = torch.where(valid, dt_s, torch.zeros_like(dt_s))
    transform = current_from_previous(lidar2global, state.lidar2global)
    eye = torch.eye(4, dtype=transform.dtype, device=transform.device)
    transform = torch.where(valid[:, None, None], transform, eye)
    boxes = compensate_boxes(state.boxes.detach(), transform, dt_s)
    keep = valid[:, None, None]
    return CarriedInstances(
        features=torch.where(keep, state.features.detach(), 0.0),
        boxes=torch.where(keep, boxes, 0.0),
        confidence=torch.where(valid[:, None], state.confidence.detach(), 0.0),
        valid=valid,
    )


def write_state(final: Detections, carried_confidence: Tensor, valid: Tensor,
                num_instances: int, confidence_decay: float, scene_ids: Tensor,
                timestamps_us: Tensor, lidar2global: Tensor) -> PerceptionState:
    """The next cycle's state: the top-K instances of this cycle by confidence, detached.

    Args:
        final: this cycle's last-layer `Detections` (B, Q, ...); where ``valid``, its first K
            instances are the carried ones.
        carried_confidence: (B, K) the carried instances' confidence (zeros where not valid).
        valid: (B,) the row used carried instances this cycle.
        num_instances: K.
        confidence_decay: a carried instance keeps max(decay * its confidence, current score),
            so an object seen once fades over a few cycles instead of vanishing.
        scene_ids, timestamps_us, lidar2global: (B,) int64, (B,) int64, (B, 4, 4) float64 of
            this cycle.
    """
    K = num_instances
    confidence = final.scores.detach().float()  # (B, Q); float32 also under autocast
    decayed = torch.maximum(confidence[:, :K], confidence_decay * carried_confidence)
    confidence[:, :K] = torch.where(valid[:, None], decayed, confidence[:, :K])
    top, index = confidence.topk(K, dim=1)  # (B, K)
    features = final.features.detach().float().gather(
        1, index[..., None].expand(-1, -1, final.features.shape[-1]))
    boxes = final.boxes.detach().float().gather(1, index[..., None].expand(-1, -1, 10))
    return PerceptionState(features=features, boxes=boxes, confidence=top,
                           valid=torch.ones_like(valid), scene_ids=scene_ids.clone(),
                           timestamps_us=timestamps_us.clone(),
                           lidar2global=lidar2global.double().clone())

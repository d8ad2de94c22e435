"""SparseDrive's motion decoder: each kept detection's forecasts as positions.

Upstream ``SparseBox3DMotionDecoder`` with tracking ids present: the ``num_output`` instances of
highest best-class score are kept, rescored by sigmoid(centerness) and re-sorted (the detection
decoder's order); each gets its Km forecasts (cumulated increments + its centre), their scores,
and its decoded anchor queue.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from stabledrive.models.perception.sparsedrive_outputs import decode_sparsedrive_boxes
from stabledrive.models.sparsedrive.motion_boxes import X, Y

__all__ = ["MotionDecoding", "decode_motion"]


@dataclass(frozen=True)
class MotionDecoding:
    """The kept detections' forecasts, best detection score first; current lidar frame [m].

    Attributes:
        instance_index: (B, O) int64 the kept instances' indices among the N detections.
        scores: (B, O) detection score (best class x sigmoid centerness).
        labels: (B, O) int64 best class.
        trajectories: (B, O, Km, Ta, 2) future positions.
        trajectory_scores: (B, O, Km) sigmoid mode scores.
        anchor_queue: (B, O, L, 10) the queued anchors, decoded (``decode_sparsedrive_boxes``).
        period: (B, O) int64 queued frames of each.
    """

    instance_index: Tensor
    scores: Tensor
    labels: Tensor
    trajectories: Tensor
    trajectory_scores: Tensor
    anchor_queue: Tensor
    period: Tensor


def decode_motion(detection_logits: Tensor, detection_anchors: Tensor, quality: Tensor | None,
                  motion_logits: Tensor, motion_increments: Tensor, agent_anchor_queue: Tensor,
                  agent_period: Tensor, num_output: int) -> MotionDecoding:
    """Decode one frame.

    Args:
        detection_logits: (B, N, classes); detection_anchors: (B, N, 11) last layer.
        quality: (B, N, 2) centerness / yawness logits, or None (no rescoring).
        motion_logits: (B, N, Km); motion_increments: (B, N, Km, Ta, 2) last refinement.
        agent_anchor_queue: (B, N, L, 11) and agent_period (B, N): the queue after this frame.
        num_output: O.
    """
    best_scores, labels = detection_logits.sigmoid().max(dim=-1)  # (B, N)
    scores, index = best_scores.topk(num_output, dim=1, sorted=True)  # (B, O)
    if quality is not None:
        centerness = torch.gather(quality[..., 0], 1, index).sigmoid()
        scores, order = torch.sort(scores * centerness, dim=1, descending=True)
        index = torch.gather(index, 1, order)

    def take(values: Tensor) -> Tensor:
        view = index.reshape(*index.shape, *([1] * (values.dim() - 2)))
        return torch.gather(values, 1, view.expand(-1, -1, *values.shape[2:]))

    boxes = decode_sparsedrive_boxes(take(detection_anchors))  # (B, O, 10)
    trajectories = take(motion_increments).cumsum(dim=-2) + boxes[:, :, None, None, X:Y + 1]
    return MotionDecoding(instance_index=index, scores=scores,
                          labels=take(labels[..., None])[..., 0], trajectories=trajectories,
                          trajectory_scores=take(motion_logits.sigmoid()),
                          anchor_queue=decode_sparsedrive_boxes(take(agent_anchor_queue)),
                          period=take(agent_period[..., None])[..., 0])

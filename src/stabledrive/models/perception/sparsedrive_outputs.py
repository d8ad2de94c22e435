"""SparseDrive's test-time post-processing of its detection and map heads (issue #24 item 4).

What upstream's ``SparseBox3DDecoder`` / ``SparsePoint3DDecoder`` make of the last decoder
layer's raw outputs, as plain functions a SparseDrive-exact model calls; the golden test
(``tests/models/perception/test_sparsedrive_outputs.py``) checks them against upstream's recorded
``post_process`` output of the reduced model (``tests/data/sparsedrive``).

Detection (the head has instance ids, so upstream "squeezes" the classes: one class per
instance), per row:

1. ``sigmoid`` of the (Q, NC) class logits, then the best class of each instance (max over
   classes; its index is the label);
2. the ``num_output`` (300) instances with the highest of those scores, descending;
3. score = that class score x ``sigmoid`` of the instance's centerness logit (quality index 0;
   index 1 is yawness, unused at test time), then re-sorted descending; the score before the
   factor is kept as ``class_scores``, aligned with the boxes (upstream's ``cls_scores`` is
   not permuted by that re-sort: its k-th entry is the k-th best class score, not box k's;
   upstream reads it only for the tracking threshold);
4. boxes decoded from upstream's 11-number encoding ``[x, y, z, log w, log l, log h, sin yaw,
   cos yaw, vx, vy, vz]`` to ``[x, y, z, w, l, h, yaw, vx, vy, vz]`` (sizes ``exp``, yaw
   ``atan2(sin, cos)``), current LIDAR_TOP frame, m, rad, m/s. Upstream's ``w`` slot holds the
   nuScenes box length and its ``l`` slot the width (its info files store ``wlh[[1, 0, 2]]``).

Map, per row: ``sigmoid`` of the (M, C) class logits, the M best of the M x C flattened
(instance, class) pairs, descending (an instance may appear twice, with two classes); no
quality factor.

Dimension names: B rows, Q detection instances, NC detection classes, K kept, M map instances,
C map classes, N points per polyline.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

__all__ = ["SPARSEDRIVE_NUM_DETECTIONS", "TopDetections", "TopMapInstances",
           "decode_sparsedrive_boxes", "top_detections", "top_map_instances"]

#: Detections kept per sample by upstream's decoder (``num_output``).
SPARSEDRIVE_NUM_DETECTIONS = 300
#: Index of centerness in the quality head's output (``CNS``; ``YNS`` = 1 is yawness).
CENTERNESS = 0


def decode_sparsedrive_boxes(boxes: Tensor) -> Tensor:
    """Upstream's box decoding: (..., 11) encoded -> (..., 10) ``[x, y, z, w, l, h, yaw, vx, vy,
    vz]`` (module docstring, step 4)."""
    if boxes.shape[-1] != 11:
        raise ValueError(f"decode_sparsedrive_boxes: boxes must be (..., 11) [x, y, z, log w, "
                         f"log l, log h, sin yaw, cos yaw, vx, vy, vz], got {tuple(boxes.shape)}")
    yaw = torch.atan2(boxes[..., 6], boxes[..., 7])
    return torch.cat([boxes[..., :3], boxes[..., 3:6].exp(), yaw[..., None], boxes[..., 8:]],
                     dim=-1)


@dataclass(frozen=True)
class TopDetections:
    """The kept detections of a batch, best first.

    Attributes:
        boxes: (B, K, 10) decoded boxes ``[x, y, z, w, l, h, yaw, vx, vy, vz]`` (upstream's slot
            order: ``w`` is the nuScenes length, ``l`` the width), lidar frame, m / rad / m/s.
        scores: (B, K) class score x sigmoid(centerness), descending.
        labels: (B, K) int64 best class (index into the nuScenes detection 10).
        class_scores: (B, K) the class score before the centerness factor.
        indices: (B, K) int64 instance index of each kept detection.
    """

    boxes: Tensor
    scores: Tensor
    labels: Tensor
    class_scores: Tensor
    indices: Tensor


def top_detections(class_logits: Tensor, quality_logits: Tensor, boxes: Tensor,
                   num_output: int = SPARSEDRIVE_NUM_DETECTIONS) -> TopDetections:
    """SparseDrive's detection post-processing of one decoder layer (module docstring).

    Args:
        class_logits: (B, Q, NC) class logits before sigmoid.
        quality_logits: (B, Q, 2) [centerness, yawness] logits before sigmoid.
        boxes: (B, Q, 11) upstream-encoded boxes (``decode_sparsedrive_boxes``).
        num_output: K instances kept per row (at most Q).

    Returns:
        ``TopDetections`` with K = min(num_output, Q).
    """
    B, Q = class_logits.shape[:2]
    for name, value, width in (("quality_logits", quality_logits, 2), ("boxes", boxes, 11)):
        if tuple(value.shape) != (B, Q, width):
            raise ValueError(f"top_detections: {name} must be ({B}, {Q}, {width}) like "
                             f"class_logits {tuple(class_logits.shape)}, got "
                             f"{tuple(value.shape)}")
    best, labels = class_logits.sigmoid().max(dim=-1)  # (B, Q)
    class_scores, indices = best.topk(min(num_output, Q), dim=1)
    centerness = torch.gather(quality_logits[..., CENTERNESS], 1, indices).sigmoid()
    scores, order = torch.sort(class_scores * centerness, dim=1, descending=True)
    indices = torch.gather(indices, 1, order)
    class_scores = torch.gather(class_scores, 1, order)
    rows = torch.arange(B, device=indices.device)[:, None]
    return TopDetections(boxes=decode_sparsedrive_boxes(boxes[rows, indices]), scores=scores,
                         labels=labels[rows, indices], class_scores=class_scores,
                         indices=indices)


@dataclass(frozen=True)
class TopMapInstances:
    """The map head's ranked (instance, class) pairs of a batch, best first.

    Attributes:
        points: (B, M, N, 2) polyline of each pair, lidar frame, m.
        scores: (B, M) sigmoid class score, descending.
        labels: (B, M) int64 class of each pair.
        indices: (B, M) int64 map instance of each pair.
    """

    points: Tensor
    scores: Tensor
    labels: Tensor
    indices: Tensor


def top_map_instances(class_logits: Tensor, points: Tensor) -> TopMapInstances:
    """SparseDrive's map post-processing of one decoder layer (module docstring).

    Args:
        class_logits: (B, M, C) class logits before sigmoid.
        points: (B, M, 2 N) or (B, M, N, 2) polylines, lidar frame, m.

    Returns:
        ``TopMapInstances`` with M pairs per row.
    """
    B, M, C = class_logits.shape
    if points.shape[:2] != (B, M) or points.shape[2:].numel() % 2:
        raise ValueError(f"top_map_instances: points must be ({B}, {M}, 2 N) or ({B}, {M}, N, "
                         f"2) like class_logits {tuple(class_logits.shape)}, got "
                         f"{tuple(points.shape)}")
    scores, flat = class_logits.sigmoid().flatten(start_dim=1).topk(M, dim=1)
    indices = torch.div(flat, C, rounding_mode="floor")
    rows = torch.arange(B, device=flat.device)[:, None]
    return TopMapInstances(points=points.reshape(B, M, -1, 2)[rows, indices], scores=scores,
                           labels=flat % C, indices=indices)

"""SparseDrive's instance queue: each agent's and the ego's last few frames, and the ego instance.

The queue is state passed in and returned (``MotionQueueState``); ``InstanceQueue`` holds only
the ego's parameters (the front-camera feature encoder, the fixed ego anchor). Per frame
(upstream ``InstanceQueue.get``, ``cache_motion``, ``cache_planning``): previous anchors move into
the current lidar frame (``project_anchors``); agents continue their queue by tracking id when
the previous confidence passes the threshold; the current detections are appended; the ego
feature comes from the front camera and the ego anchor is the fixed box with vy = the previous
frame's *predicted* forward speed - no pose history. After the head, the ego's queued feature is
replaced by its refined one. A time gap (the detection bank's continuity mask false) zeroes the
ego speed and restarts its period; no state or a new batch size restarts everything.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor, nn

from stabledrive.config.sparsedrive_motion import MotionPlanningConfig
from stabledrive.models.sparsedrive.motion_boxes import (VY, current_from_previous,
                                                         project_anchors)

__all__ = ["EGO_ANCHOR", "STATUS_FORWARD_SPEED", "InstanceQueue", "MotionQueueState",
           "QueueReadout"]

#: The ego box as an anchor: 0.5 m ahead of the lidar, bottom at the ground (-1.84 m), 4.08 m
#: long along its heading, 1.73 m wide, 1.56 m high, heading +y (sin 1, cos 0), at rest.
EGO_ANCHOR = (0.0, 0.5, -1.84 + 1.56 / 2, 4.08, 1.73, 1.56)
#: Index of the forward speed [m/s] in the predicted ego status (CAN-bus velocity x).
STATUS_FORWARD_SPEED = 6


@dataclass(frozen=True)
class MotionQueueState:
    """The queue after one frame; anchors in that frame's lidar frame. L = frames queued.

    Attributes:
        agent_features: (B, N, L, D) detection features, oldest first.
        agent_anchors: (B, N, L, 11) detection anchors.
        agent_period: (B, N) int64, how many of the L entries belong to this agent (1..L).
        ego_features: (B, 1, L, D) the ego's refined features.
        ego_anchors: (B, 1, L, 11) the ego anchors.
        ego_period: (B, 1) int64, as ``agent_period`` for the ego.
        ego_status: (B, 1, S) the status the head predicted (index 6: forward speed [m/s]).
        instance_id: (B, N) int64 the detections' tracking ids (-1: none).
        confidence: (B, N) their best-class sigmoid score.
        global_from_lidar: (B, 4, 4) float64 the frame's lidar -> global pose.
    """

    agent_features: Tensor
    agent_anchors: Tensor
    agent_period: Tensor
    ego_features: Tensor
    ego_anchors: Tensor
    ego_period: Tensor
    ego_status: Tensor
    instance_id: Tensor
    confidence: Tensor
    global_from_lidar: Tensor

    @property
    def batch_size(self) -> int:
        return int(self.agent_period.shape[0])


@dataclass(frozen=True)
class QueueReadout:
    """The queue with the current frame appended (last), as the head reads it this frame.

    Attributes:
        ego_feature: (B, 1, D) the ego instance's feature, from the front camera.
        ego_anchor: (B, 1, 11) the ego anchor.
        agent_features, agent_anchors, agent_period, ego_features, ego_anchors, ego_period: as in
            ``MotionQueueState``, anchors in the current lidar frame.
        instance_id: (B, N) int64 the current tracking ids.
        global_from_lidar: (B, 4, 4) the current lidar -> global pose.
    """

    ego_feature: Tensor
    ego_anchor: Tensor
    agent_features: Tensor
    agent_anchors: Tensor
    agent_period: Tensor
    ego_features: Tensor
    ego_anchors: Tensor
    ego_period: Tensor
    instance_id: Tensor
    global_from_lidar: Tensor

    @property
    def temporal_features(self) -> Tensor:
        """(B, N + 1, L, D): agents, then the ego."""
        return torch.cat([self.agent_features, self.ego_features], dim=1)

    @property
    def temporal_anchors(self) -> Tensor:
        """(B, N + 1, L, 11): agents, then the ego."""
        return torch.cat([self.agent_anchors, self.ego_anchors], dim=1)

    @property
    def temporal_ignore(self) -> Tensor:
        """(B, N + 1, L) bool: True where an entry is older than the instance's track."""
        period = torch.cat([self.agent_period, self.ego_period], dim=1)  # (B, N + 1)
        length = self.agent_features.shape[2]
        age = torch.arange(length, 0, -1, device=period.device)  # (L,) oldest = L
        return age[None, None] > period[..., None]


class InstanceQueue(nn.Module):
    """The ego instance's parameters and the queue update (upstream ``InstanceQueue``).

    Args:
        config: the head's config (embed_dims, queue_length, tracking_threshold,
            ego_pool_kernel).
    """

    def __init__(self, config: MotionPlanningConfig) -> None:
        super().__init__()
        self.queue_length = config.queue_length
        self.tracking_threshold = config.tracking_threshold
        width = config.embed_dims
        self.ego_feature_encoder = nn.Sequential(
            nn.Conv2d(width, width, 3, stride=1, padding=1, bias=False), nn.BatchNorm2d(width),
            nn.Conv2d(width, width, 3, stride=2, padding=1, bias=False), nn.BatchNorm2d(width),
            nn.ReLU(), nn.AvgPool2d(config.ego_pool_kernel),
        )
        x, y, z, length, width_m, height = EGO_ANCHOR
        anchor = torch.tensor([[x, y, z, length, width_m, height, 1.0, 0.0, 0.0, 0.0, 0.0]],
                              dtype=torch.float64)
        anchor[:, 3:6] = anchor[:, 3:6].log()
        # A frozen Parameter, not a buffer, so the key is in the checkpoint as upstream's is.
        self.ego_anchor = nn.Parameter(anchor.float(), requires_grad=False)  # (1, 11)

    def encode_ego(self, front_feature: Tensor) -> Tensor:
        """The front camera's stride-32 map (B, D, h, w) -> the ego feature (B, 1, D)."""
        pooled = self.ego_feature_encoder(front_feature)  # (B, D, 1, 1) for upstream sizes
        return pooled.flatten(2).squeeze(-1).unsqueeze(1)

    def read(self, state: MotionQueueState | None, features: Tensor, anchors: Tensor,
             instance_id: Tensor, front_feature: Tensor, global_from_lidar: Tensor,
             continuous: Tensor | None) -> QueueReadout:
        """Append the current frame to the queue (``close`` finishes the frame's state).

        Args:
            state: the previous frame's state, or None (first frame / reset).
            features: (B, N, D) the detection head's instance features.
            anchors: (B, N, 11) its last layer's anchors (current lidar frame).
            instance_id: (B, N) int64 tracking ids.
            front_feature: (B, D, h, w) the front camera's stride-32 feature map.
            global_from_lidar: (B, 4, 4) this frame's lidar -> global pose.
            continuous: (B,) bool, the detection instance bank's "previous frame within the
                time limit" mask; needed whenever ``state`` is used.
        """
        batch = features.shape[0]
        history = state if state is not None and state.batch_size == batch else None
        ego_feature = self.encode_ego(front_feature)
        ego_anchor = self.ego_anchor[None].expand(batch, 1, -1).clone()  # (B, 1, 11)
        if history is None:
            agent_features, agent_anchors = features[:, :, None], anchors[:, :, None]
            agent_period = features.new_ones(features.shape[:2], dtype=torch.long)
            ego_features, ego_anchors = ego_feature[:, :, None], ego_anchor[:, :, None]
            ego_period = features.new_ones((batch, 1), dtype=torch.long)
        else:
            if continuous is None:
                raise ValueError("InstanceQueue.read: `continuous` (B,) is required when a "
                                 "previous state is given")
            transform = current_from_previous(global_from_lidar, history.global_from_lidar,
                                              anchors.dtype)
            match = instance_id[:, :, None] == history.instance_id[:, None, :]  # (B, N, N')
            if self.tracking_threshold > 0:
                match = match & (history.confidence > self.tracking_threshold)[:, None, :]
            weights = match.to(features.dtype)
            # A 0/1 matrix product: each agent takes the queue of the previous instance with its
            # id (the sum of all of them if an id repeats, as upstream's masked sum does).
            agent_features = _append(torch.einsum("bnm,bmld->bnld", weights,
                                                  history.agent_features),
                                     features, self.queue_length)
            previous_anchors = project_anchors(history.agent_anchors, transform)
            agent_anchors = _append(torch.einsum("bnm,bmld->bnld", weights, previous_anchors),
                                    anchors, self.queue_length)
            agent_period = (match.long() * history.agent_period[:, None, :]).sum(dim=2)
            agent_period = (agent_period + 1).clamp(0, self.queue_length)
            status = torch.where(continuous[:, None, None], history.ego_status,
                                 history.ego_status.new_zeros(()))
            ego_anchor[..., VY] = status[..., STATUS_FORWARD_SPEED]
            ego_features = _append(history.ego_features, ego_feature, self.queue_length)
            ego_anchors = _append(project_anchors(history.ego_anchors, transform), ego_anchor,
                                  self.queue_length)
            ego_period = torch.where(continuous[:, None], history.ego_period,
                                     history.ego_period.new_zeros(()))
            ego_period = (ego_period + 1).clamp(0, self.queue_length)
        return QueueReadout(
            ego_feature=ego_feature, ego_anchor=ego_anchor,
            agent_features=agent_features.detach(), agent_anchors=agent_anchors.detach(),
            agent_period=agent_period, ego_features=ego_features.detach(),
            ego_anchors=ego_anchors.detach(), ego_period=ego_period, instance_id=instance_id,
            global_from_lidar=global_from_lidar)

    @staticmethod
    def close(readout: QueueReadout, refined_ego_feature: Tensor, ego_status: Tensor,
              detection_logits: Tensor) -> MotionQueueState:
        """The state for the next frame.

        Args:
            readout: this frame's ``read``.
            refined_ego_feature: (B, 1, D) the ego feature after the head's layers.
            ego_status: (B, 1, S) the predicted ego status of the last refinement.
            detection_logits: (B, N, classes) the detection head's last-layer logits.
        """
        ego_features = torch.cat([readout.ego_features[:, :, :-1],
                                  refined_ego_feature.detach()[:, :, None]], dim=2)
        confidence = detection_logits.detach().sigmoid().max(dim=-1).values
        return MotionQueueState(
            agent_features=readout.agent_features, agent_anchors=readout.agent_anchors,
            agent_period=readout.agent_period, ego_features=ego_features,
            ego_anchors=readout.ego_anchors, ego_period=readout.ego_period,
            ego_status=ego_status.detach(), instance_id=readout.instance_id,
            confidence=confidence, global_from_lidar=readout.global_from_lidar)


def _append(queue: Tensor, current: Tensor, queue_length: int) -> Tensor:
    """Queue (B, M, L, F) + current (B, M, F) -> (B, M, min(L + 1, queue_length), F)."""
    return torch.cat([queue, current[:, :, None]], dim=2)[:, :, -queue_length:]

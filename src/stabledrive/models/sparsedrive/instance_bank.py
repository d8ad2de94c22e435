"""The instance bank of a Sparse4D head: learned anchors and the instances carried over frames.

What upstream keeps in module attributes between frames is an explicit, frozen
`InstanceBankState` here: the head takes the previous state and returns the new one, so a test
(or a runner) can unroll frames and reset by passing None.
"""

from __future__ import annotations

import dataclasses

import torch
from torch import nn


@dataclasses.dataclass(frozen=True)
class InstanceBankState:
    """Instances cached at the end of a frame for the next one.

    Attributes:
        feature: (B, K, D) carried instance features (detached).
        anchor: (B, K, S) carried anchors in that frame's lidar frame.
        confidence: (B, K) their sigmoid confidence (decayed max over frames).
        timestamp: (B,) that frame's time [s] (float64 recommended).
        global_from_lidar: (B, 4, 4) float64 that frame's lidar -> global pose.
        instance_id: (B, A) track ids (-1 none) after the frame, or None (map head).
        next_id: the next unused track id.
    """

    feature: torch.Tensor
    anchor: torch.Tensor
    confidence: torch.Tensor
    timestamp: torch.Tensor
    global_from_lidar: torch.Tensor
    instance_id: torch.Tensor | None = None
    next_id: int = 0


@dataclasses.dataclass(frozen=True)
class CarriedInstances:
    """The previous frame's instances prepared for the current one (see `InstanceBank.carry`).

    Attributes:
        feature: (B, K, D). anchor: (B, K, S), projected into the current lidar frame.
        confidence: (B, K) previous confidences, zeroed where ``mask`` is False.
        mask: (B,) bool, the previous frame is within ``max_time_interval``.
        instance_id: (B, A) ids (-1 where ``mask`` is False) or None.
        next_id: as in the state.
    """

    feature: torch.Tensor
    anchor: torch.Tensor
    confidence: torch.Tensor
    mask: torch.Tensor
    instance_id: torch.Tensor | None
    next_id: int


def top_k(confidence: torch.Tensor, k: int, *inputs: torch.Tensor
          ) -> tuple[torch.Tensor, list[torch.Tensor]]:
    """The k most confident rows of (B, N, ...) inputs by (B, N) confidence, best first."""
    values, indices = torch.topk(confidence, k, dim=1)
    rows = [torch.gather(x, 1, indices.reshape(indices.shape + (1,) * (x.dim() - 2))
                         .expand((-1, -1) + x.shape[2:])) for x in inputs]
    return values, rows


class InstanceBank(nn.Module):
    """Learned anchors (A, S) and instance features (A, D), and the temporal merge rule.

    Parameters ``anchor`` and ``instance_feature`` and the submodule ``anchor_handler`` (the
    key-point generator whose `anchor_projection` moves carried anchors) are named as upstream.
    """

    def __init__(self, num_anchor: int, embed_dims: int, anchor_dims: int,
                 anchor_handler: nn.Module, num_temp_instances: int,
                 confidence_decay: float, max_time_interval: float,
                 default_time_interval: float, feature_grad: bool) -> None:
        super().__init__()
        self.num_anchor = num_anchor
        self.num_temp_instances = num_temp_instances
        self.confidence_decay = confidence_decay
        self.max_time_interval = max_time_interval
        self.default_time_interval = default_time_interval
        self.anchor_handler = anchor_handler
        self.anchor = nn.Parameter(torch.zeros(num_anchor, anchor_dims))
        self.instance_feature = nn.Parameter(torch.zeros(num_anchor, embed_dims),
                                             requires_grad=feature_grad)

    def initial(self, batch_size: int) -> tuple[torch.Tensor, torch.Tensor]:
        """The learned instances tiled over the batch: features (B, A, D), anchors (B, A, S)."""
        return (self.instance_feature[None].expand(batch_size, -1, -1),
                self.anchor[None].expand(batch_size, -1, -1))

    def carry(self, state: InstanceBankState | None, timestamp: torch.Tensor,
              lidar_from_global: torch.Tensor, keep: torch.Tensor | None = None
              ) -> tuple[CarriedInstances | None, torch.Tensor]:
        """The previous frame's instances in the current frame, and dt per sample.

        Args:
            state: the previous frame's state, or None (a new sequence).
            timestamp: (B,) current time [s]. lidar_from_global: (B, 4, 4) current pose inverse.
            keep: (B,) bool, False drops a row's carried instances whatever its time gap
                (`FrameInputs.keep_history`); None keeps every row.

        Returns:
            (carried or None, time_interval (B,) [s]): dt is the real gap when it is non-zero
            and within ``max_time_interval``, else ``default_time_interval``.
        """
        batch = timestamp.shape[0]
        dtype = self.instance_feature.dtype
        if state is None or state.anchor.shape[0] != batch:
            return None, torch.full((batch,), self.default_time_interval, dtype=dtype,
                                    device=timestamp.device)
        time_interval = (timestamp - state.timestamp).to(dtype)
        mask = torch.abs(time_interval) <= self.max_time_interval
        if keep is not None:
            mask = mask & keep.to(mask.device)
        current_from_previous = (lidar_from_global.double()
                                 @ state.global_from_lidar.double())
        anchor = self.anchor_handler.anchor_projection(  # type: ignore[operator]
            state.anchor, current_from_previous, -time_interval)
        instance_id = state.instance_id
        if instance_id is not None:
            instance_id = torch.where(mask[:, None], instance_id, instance_id.new_tensor(-1))
        carried = CarriedInstances(
            feature=state.feature, anchor=anchor,
            confidence=torch.where(mask[:, None], state.confidence,
                                   state.confidence.new_tensor(0.0)),
            mask=mask, instance_id=instance_id, next_id=state.next_id)
        valid = torch.logical_and(time_interval != 0, mask)
        time_interval = torch.where(valid, time_interval,
                                    time_interval.new_tensor(self.default_time_interval))
        return carried, time_interval

    def update(self, instance_feature: torch.Tensor, anchor: torch.Tensor,
               cls_logits: torch.Tensor, carried: CarriedInstances | None
               ) -> tuple[torch.Tensor, torch.Tensor]:
        """After the single-frame layers: the carried instances replace all but the A - K most
        confident current ones (by max class logit), where ``carried.mask`` holds."""
        if carried is None:
            return instance_feature, anchor
        num_new = self.num_anchor - self.num_temp_instances
        _, (new_feature, new_anchor) = top_k(cls_logits.max(dim=-1).values, num_new,
                                             instance_feature, anchor)
        merged_feature = torch.cat([carried.feature, new_feature], dim=1)
        merged_anchor = torch.cat([carried.anchor, new_anchor], dim=1)
        keep = carried.mask[:, None, None]
        return (torch.where(keep, merged_feature, instance_feature),
                torch.where(keep, merged_anchor, anchor))

    def cache(self, instance_feature: torch.Tensor, anchor: torch.Tensor,
              cls_logits: torch.Tensor, carried: CarriedInstances | None,
              timestamp: torch.Tensor, global_from_lidar: torch.Tensor,
              instance_id: torch.Tensor | None = None, next_id: int = 0
              ) -> InstanceBankState | None:
        """The K most confident final instances as the next frame's state (None if K = 0).

        The first K rows (the carried slots) keep max(decay x previous, current) confidence.
        """
        if self.num_temp_instances <= 0:
            return None
        confidence = cls_logits.detach().max(dim=-1).values.sigmoid()
        if carried is not None:
            slots = self.num_temp_instances
            decayed = torch.maximum(carried.confidence * self.confidence_decay,
                                    confidence[:, :slots])
            confidence = torch.cat([decayed, confidence[:, slots:]], dim=1)
        top_confidence, (feature, top_anchor) = top_k(
            confidence, self.num_temp_instances, instance_feature.detach(), anchor.detach())
        if instance_id is not None:
            _, (top_id,) = top_k(confidence, self.num_temp_instances, instance_id[..., None])
            pad = instance_id.new_full((instance_id.shape[0],
                                        self.num_anchor - self.num_temp_instances), -1)
            instance_id = torch.cat([top_id[..., 0], pad], dim=1)
        return InstanceBankState(feature=feature, anchor=top_anchor, confidence=top_confidence,
                                 timestamp=timestamp, global_from_lidar=global_from_lidar,
                                 instance_id=instance_id, next_id=next_id)

    @staticmethod
    def assign_instance_id(cls_logits: torch.Tensor, carried: CarriedInstances | None,
                           ) -> tuple[torch.Tensor, int]:
        """Track ids (B, A): carried slots keep theirs, every other instance gets a new one.

        Returns the ids and the next unused id (ids count across the batch, as upstream).
        """
        instance_id = torch.full(cls_logits.shape[:2], -1, dtype=torch.long,
                                 device=cls_logits.device)
        next_id = 0 if carried is None else carried.next_id
        if carried is not None and carried.instance_id is not None:
            instance_id[:, :carried.instance_id.shape[1]] = carried.instance_id
        new = instance_id < 0
        count = int(new.sum())
        instance_id[new] = torch.arange(count, device=instance_id.device) + next_id
        return instance_id, next_id + count

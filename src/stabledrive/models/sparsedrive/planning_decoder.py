"""SparseDrive's planning decoder: command branch, collision-aware rescoring, the final plan.

Upstream ``HierarchicalPlanningDecoder``: the plans of the given command (upstream feeds the
ground-truth command, at test time too) are rescored - a mode whose ego box meets the box of a
confident detection (score >= 0.5) moving along its most likely forecast gets -999 on its logit,
unless every mode does - and the best logit's plan is the final plan.

Kept upstream quirk (``_shift_first_rows``): the intended 0.5 m forward shift of the ego boxes
is applied to the first two *rows* of the flattened (pair, 7) box table, with the cos / sin of
the seventh row, not to the x / y columns; the golden-equality test needs it, so it stays.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import Tensor

from stabledrive.models.sparsedrive.motion_boxes import COS_YAW, SIN_YAW, SIZE, X, Y

__all__ = ["EGO_SIZE_M", "PlanningDecision", "collision_rescore", "corners_in_boxes",
           "decode_planning", "trajectory_yaw"]

#: The ego box the rescoring uses, (along heading, across, height) [m], before the 1.1 margin.
EGO_SIZE_M = (4.08, 1.73, 1.56)
_VETO = -999.0


@dataclass(frozen=True)
class PlanningDecision:
    """The decoded plans of one frame, in the current lidar frame (x right, y forward) [m].

    Attributes:
        scores: (B, C, K) sigmoid scores; the commanded branch's after rescoring.
        plans: (B, C, K, T, 2) positions of every plan.
        final_plan: (B, T, 2) the chosen plan's positions.
        command: (B,) int64 the branch used (0 right, 1 left, 2 straight).
        mode: (B,) int64 the chosen mode within it.
    """

    scores: Tensor
    plans: Tensor
    final_plan: Tensor
    command: Tensor
    mode: Tensor


def decode_planning(plan_logits: Tensor, plan_increments: Tensor, command: Tensor,
                    motion_logits: Tensor, motion_increments: Tensor, detection_anchors: Tensor,
                    detection_confidence: Tensor, num_modes: int,
                    use_rescore: bool = True) -> PlanningDecision:
    """Choose the plan of one frame.

    Args:
        plan_logits: (B, 1, C*K) the last refinement's plan logits.
        plan_increments: (B, 1, C*K, T, 2) its per-step displacements [m].
        command: (B, C) one-hot driving command (upstream: the ground truth's).
        motion_logits: (B, N, Km), motion_increments (B, N, Km, Ta, 2): agent forecasts.
        detection_anchors: (B, N, 11) detection anchors; detection_confidence (B, N) scores.
        num_modes: K.
        use_rescore: veto colliding modes first.
    """
    batch = plan_logits.shape[0]
    logits = plan_logits.reshape(batch, -1, num_modes)  # (B, C, K)
    plans = plan_increments.reshape(batch, logits.shape[1], num_modes,
                                    *plan_increments.shape[-2:]).cumsum(dim=-2)
    rows = torch.arange(batch, device=logits.device)
    branch = command.argmax(dim=-1)
    chosen_logits = logits[rows, branch]  # (B, K)
    chosen_plans = plans[rows, branch]  # (B, K, T, 2)
    if use_rescore:
        chosen_logits = collision_rescore(chosen_logits, chosen_plans, motion_logits.sigmoid(),
                                          motion_increments, detection_anchors,
                                          detection_confidence)
    all_logits = logits.detach().clone()
    all_logits[rows, branch] = chosen_logits
    mode = chosen_logits.argmax(dim=-1)
    return PlanningDecision(scores=all_logits.sigmoid(), plans=plans,
                            final_plan=chosen_plans[rows, mode], command=branch, mode=mode)


def trajectory_yaw(positions: Tensor, start_yaw: Tensor | float,
                   static_distance_m: float = 0.5) -> Tensor:
    """Headings (..., S) [rad] along trajectories (..., S, 2) whose first point is the start.

    Central differences inside, a backward difference at the end, ``start_yaw`` (broadcast to
    (...)) at the start; a trajectory that ends within ``static_distance_m`` of its start keeps
    ``start_yaw`` throughout (a standing object's heading from noise would be arbitrary).
    """
    yaw = positions.new_zeros(positions.shape[:-1])
    delta = positions[..., 2:, :] - positions[..., :-2, :]
    yaw[..., 1:-1] = torch.atan2(delta[..., 1], delta[..., 0])
    last = positions[..., -1, :] - positions[..., -2, :]
    yaw[..., -1] = torch.atan2(last[..., 1], last[..., 0])
    yaw[..., 0] = start_yaw
    moved = torch.linalg.norm(positions[..., -1, :] - positions[..., 0, :], dim=-1)
    return torch.where((moved < static_distance_m)[..., None], yaw[..., :1], yaw)


def collision_rescore(plan_logits: Tensor, plans: Tensor, motion_scores: Tensor,
                      motion_increments: Tensor, detection_anchors: Tensor,
                      detection_confidence: Tensor, score_threshold: float = 0.5,
                      size_margin: float = 1.1) -> Tensor:
    """Plan logits (B, K) with -999 on each mode that collides, unless all modes collide.

    Args:
        plan_logits: (B, K); plans: (B, K, T, 2) positions [m] of the commanded branch.
        motion_scores: (B, N, Km) sigmoid mode scores; motion_increments (B, N, Km, Ta, 2),
            Ta >= T; each agent follows its best mode.
        detection_anchors: (B, N, 11); agents below ``score_threshold`` in
            ``detection_confidence`` (B, N) are moved out of the way (1e6).
    """
    batch, num_modes, steps = plans.shape[:3]
    if motion_increments.shape[-2] < steps:
        raise ValueError(f"collision_rescore: the agents' forecasts have "
                         f"{motion_increments.shape[-2]} steps, the plans {steps}; the check "
                         f"needs a forecast for every planned step")
    ego_track = _with_origin(plans)  # (B, K, T + 1, 2)
    ego = plans.new_zeros(batch, num_modes, steps + 1, 7)
    ego[..., :2] = ego_track
    ego[..., 3:6] = plans.new_tensor(EGO_SIZE_M) * size_margin
    ego[..., 6] = trajectory_yaw(ego_track, math.pi / 2)

    best = motion_scores.topk(1, dim=-1).indices  # (B, N, 1)
    agent_tracks = _with_origin(motion_increments[..., :steps, :].cumsum(dim=-2))
    agent_tracks = agent_tracks + detection_anchors[:, :, None, None, X:Y + 1]
    agent_tracks = torch.gather(agent_tracks, 2,
                                best[..., None, None].expand(-1, -1, -1, steps + 1, 2))
    agents = agent_tracks.new_zeros(*agent_tracks.shape[:-1], 7)  # (B, N, 1, T + 1, 7)
    agents[..., :2] = agent_tracks
    agents[..., 3:6] = detection_anchors[:, :, None, None, SIZE].exp()
    heading = torch.atan2(detection_anchors[..., SIN_YAW], detection_anchors[..., COS_YAW])
    agents[..., 6] = trajectory_yaw(agent_tracks, heading[..., None])
    agents[detection_confidence < score_threshold] = 1e6

    ego, agents = ego[..., 1:, :], agents[..., 1:, :]  # the present step is not checked
    num_agents, num_agent_modes = agents.shape[1:3]
    ego_pairs = ego[:, None, None].expand(-1, num_agents, num_agent_modes, -1, -1, -1)
    agent_pairs = agents[:, :, :, None].expand(-1, -1, -1, num_modes, -1, -1)
    ego_pairs = _shift_first_rows(ego_pairs.reshape(-1, 7))
    agent_pairs = agent_pairs.reshape(-1, 7)
    hit = corners_in_boxes(ego_pairs, agent_pairs) | corners_in_boxes(agent_pairs, ego_pairs)
    hit = hit.reshape(batch, num_agents, num_agent_modes, num_modes, steps)
    collides = hit.permute(0, 3, 1, 2, 4).flatten(2).any(dim=-1)  # (B, K)
    collides = collides & ~collides.all(dim=-1, keepdim=True)
    return plan_logits + collides.to(plan_logits.dtype) * _VETO


def corners_in_boxes(boxes: Tensor, others: Tensor) -> Tensor:
    """(M,) bool: does any BEV corner of ``others[i]`` lie inside ``boxes[i]``?

    Boxes (M, 7) ``x, y, z, w, l, h, yaw``: ``w`` along the box's heading. The corners are
    computed in float64 from the float32 rotation terms, as upstream's numpy corner helper does.
    """
    if boxes.shape[0] == 0:
        return boxes.new_zeros(0, dtype=torch.bool)
    cos, sin = torch.cos(-boxes[:, 6]), torch.sin(-boxes[:, 6])
    offset = others[:, :2] - boxes[:, :2]
    centre_x = offset[:, 0] * cos - offset[:, 1] * sin  # others' centre in the box's frame
    centre_y = offset[:, 0] * sin + offset[:, 1] * cos
    relative_yaw = others[:, 6] - boxes[:, 6]
    corner_cos = relative_yaw.cos().double()[:, None]
    corner_sin = relative_yaw.sin().double()[:, None]
    signs = torch.tensor([[-0.5, -0.5], [-0.5, 0.5], [0.5, 0.5], [0.5, -0.5]],
                         dtype=torch.float64, device=boxes.device)
    along = others[:, None, 3].double() * signs[:, 0]  # (M, 4)
    across = others[:, None, 4].double() * signs[:, 1]
    corner_x = corner_cos * along - corner_sin * across + centre_x.double()[:, None]
    corner_y = corner_sin * along + corner_cos * across + centre_y.double()[:, None]
    half_along, half_across = boxes[:, None, 3] / 2, boxes[:, None, 4] / 2
    inside = ((corner_x <= half_along) & (corner_x >= -half_along)
              & (corner_y <= half_across) & (corner_y >= -half_across))
    return inside.any(dim=-1)


def _with_origin(track: Tensor) -> Tensor:
    """(..., S, 2) -> (..., S + 1, 2) with a zero first point."""
    return torch.cat([track.new_zeros(*track.shape[:-2], 1, 2), track], dim=-2)


def _shift_first_rows(pairs: Tensor, offset_m: float = 0.5) -> Tensor:
    """Upstream's misplaced forward shift (see the module docstring): rows 0 and 1 of the
    (M, 7) table get ``offset * cos / sin`` of row 6, element by element."""
    shifted = pairs.clone()
    shifted[0] = pairs[0] + offset_m * torch.cos(pairs[6])
    shifted[1] = pairs[1] + offset_m * torch.sin(pairs[6])
    return shifted

"""Inference-time plan selection: command branch, collision-aware rescoring, argmax (SPEC §3).

Pure, batched torch functions on the current lidar frame (x right, y forward, metres; yaw
counter-clockwise from +x, straight ahead pi/2). Nothing here is trained and nothing reads ground
truth except ``command``, the evaluator-side branch choice.

Rescoring: a mode of the command branch whose ego box (at each plan step, heading from the path)
overlaps, at the same step, any forecast agent box (top-1 mode of the motion head) of an
obstacle gets score -inf, unless every mode of the branch does; then the highest score wins.
An obstacle is a real agent whose *detection* confidence is >= the threshold (SPEC §3, as
upstream): with oracle perception every valid agent is a certain box (confidence 1,
``detection_confidence=None``); a camera front end passes its per-agent detection scores. The
motion head's mode scores only pick the forecast mode, never whether an agent counts. Boxes are
tested with the separating-axis theorem in closed form, for all
(B, K, T, A) pairs at once; touching counts as overlap.

Decisions where the spec is silent: the ego box is centred on the plan point (no forward shift);
a step shorter than ``MIN_HEADING_STEP_M`` keeps the previous heading (the ego starts at pi/2,
an agent at its current yaw), so a near-stationary path does not spin its box; an agent box keeps
its current length and width.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import Tensor

#: Steps shorter than this keep the previous heading [m] (0.5 m/s at 0.5 s per step).
MIN_HEADING_STEP_M = 0.25


@dataclass(frozen=True)
class AgentBoxes:
    """Forecast obstacle boxes of the agents over the horizon.

    Attributes:
        xy: (B, A, T, 2) float box centres [m].
        yaw: (B, A, T) float headings [rad].
        length: (B, A) float [m].
        width: (B, A) float [m].
        active: (B, A) bool real agent with detection confidence >= the threshold.
    """

    xy: Tensor
    yaw: Tensor
    length: Tensor
    width: Tensor
    active: Tensor


def path_headings(positions: Tensor, origin: Tensor, initial_yaw: Tensor,
                  min_step_m: float = MIN_HEADING_STEP_M) -> Tensor:
    """Heading of each step of a path: the direction of its displacement from the previous point.

    Args:
        positions: (..., T, 2) path points [m].
        origin: (..., 2) the point before the first step [m].
        initial_yaw: (...,) heading used until the first step of at least ``min_step_m`` [rad].
        min_step_m: shorter steps keep the previous heading [m].

    Returns:
        (..., T) headings [rad].
    """
    previous = torch.cat([origin[..., None, :], positions[..., :-1, :]], dim=-2)
    step = positions - previous  # (..., T, 2)
    raw = torch.atan2(step[..., 1], step[..., 0])  # (..., T)
    moving = step.norm(dim=-1) >= min_step_m
    steps = torch.arange(positions.shape[-2], device=positions.device)
    # Index of the last moving step at or before each step (-1: none yet).
    last_moving = torch.where(moving, steps, torch.full_like(steps, -1)).cummax(dim=-1).values
    carried = raw.gather(-1, last_moving.clamp(min=0))
    return torch.where(last_moving >= 0, carried, initial_yaw[..., None].to(raw.dtype))


def boxes_overlap(center_a: Tensor, yaw_a: Tensor, length_a: Tensor, width_a: Tensor,
                  center_b: Tensor, yaw_b: Tensor, length_b: Tensor, width_b: Tensor) -> Tensor:
    """Whether oriented rectangles a and b overlap (touching counts); all arguments broadcast.

    Separating-axis test on the four edge normals, written in closed form: on each box's own
    axes its half-extent is exact, the other box projects to hl |cos| + hw |sin| of the relative
    yaw.

    Args:
        center_a, center_b: (..., 2) centres [m].
        yaw_a, yaw_b: (...) headings along the length [rad].
        length_a, width_a, length_b, width_b: (...) full extents [m].

    Returns:
        (...) bool.
    """
    d = center_b - center_a  # (..., 2)
    dx, dy = d[..., 0], d[..., 1]
    ca, sa = torch.cos(yaw_a), torch.sin(yaw_a)
    cb, sb = torch.cos(yaw_b), torch.sin(yaw_b)
    relative = yaw_b - yaw_a
    cr, sr = torch.cos(relative).abs(), torch.sin(relative).abs()
    hla, hwa, hlb, hwb = 0.5 * length_a, 0.5 * width_a, 0.5 * length_b, 0.5 * width_b
    along_a = (dx * ca + dy * sa).abs() <= hla + hlb * cr + hwb * sr
    across_a = (-dx * sa + dy * ca).abs() <= hwa + hlb * sr + hwb * cr
    along_b = (dx * cb + dy * sb).abs() <= hlb + hla * cr + hwa * sr
    across_b = (-dx * sb + dy * cb).abs() <= hwb + hla * sr + hwa * cr
    return along_a & across_a & along_b & across_b


def forecast_agent_boxes(agent_xy: Tensor, agent_yaw: Tensor, agent_size: Tensor,
                         agent_mask: Tensor, agent_increments: Tensor, agent_logits: Tensor,
                         *, detection_confidence: Tensor | None = None,
                         confidence_threshold: float = 0.5,
                         min_step_m: float = MIN_HEADING_STEP_M) -> AgentBoxes:
    """Obstacle boxes from the motion head's top-1 forecast.

    Args:
        agent_xy: (B, A, 2) current centres [m].
        agent_yaw: (B, A) current yaw [rad].
        agent_size: (B, A, >=2) length, width (, height) [m].
        agent_mask: (B, A) bool real agent.
        agent_increments: (B, A, M, T, 2) forecast displacements per mode [m].
        agent_logits: (B, A, M) mode scores before sigmoid; the top one is the forecast.
        detection_confidence: (B, A) float in [0, 1], the perception's confidence that each
            agent exists; None = oracle perception (every real agent has confidence 1).
        confidence_threshold: a real agent is an obstacle iff its detection confidence is >=
            this.
        min_step_m: see ``path_headings``.

    Returns:
        ``AgentBoxes``; yaw from the forecast path, the current yaw until the agent moves.

    Raises:
        ValueError: ``detection_confidence`` is not (B, A).
    """
    B, A, _, T, _ = agent_increments.shape
    top = agent_logits.argmax(dim=-1)  # (B, A)
    index = top[:, :, None, None, None].expand(B, A, 1, T, 2)
    top_increments = agent_increments.gather(2, index)[:, :, 0]  # (B, A, T, 2)
    xy = agent_xy[:, :, None, :] + top_increments.cumsum(dim=-2)  # (B, A, T, 2)
    yaw = path_headings(xy, agent_xy, agent_yaw, min_step_m)
    if detection_confidence is None:
        active = agent_mask.clone()
    else:
        if tuple(detection_confidence.shape) != (B, A):
            raise ValueError(f"detection_confidence: expected (B, A) = {(B, A)}, got "
                             f"{tuple(detection_confidence.shape)}")
        active = agent_mask & (detection_confidence >= confidence_threshold)
    return AgentBoxes(xy=xy, yaw=yaw, length=agent_size[..., 0], width=agent_size[..., 1],
                      active=active)


def plan_collisions(plan_positions: Tensor, boxes: AgentBoxes, *, ego_length_m: float,
                    ego_width_m: float, min_step_m: float = MIN_HEADING_STEP_M) -> Tensor:
    """Which plans' ego boxes overlap an active agent box at the same step.

    Args:
        plan_positions: (B, K, T, 2) plans from the ego origin [m].
        boxes: the agents' forecast boxes over the same T steps.
        ego_length_m, ego_width_m: the ego box (inflation already applied) [m].
        min_step_m: see ``path_headings``.

    Returns:
        (B, K) bool.
    """
    B, K = plan_positions.shape[:2]
    origin = plan_positions.new_zeros(B, K, 2)
    straight = plan_positions.new_full((B, K), math.pi / 2)
    ego_yaw = path_headings(plan_positions, origin, straight, min_step_m)  # (B, K, T)
    overlap = boxes_overlap(
        plan_positions[:, :, :, None, :], ego_yaw[..., None],  # (B, K, T, 1, ...)
        plan_positions.new_tensor(ego_length_m), plan_positions.new_tensor(ego_width_m),
        boxes.xy.transpose(1, 2)[:, None], boxes.yaw.transpose(1, 2)[:, None],  # (B, 1, T, A)
        boxes.length[:, None, None, :], boxes.width[:, None, None, :],
    )  # (B, K, T, A)
    overlap = overlap & boxes.active[:, None, None, :]
    return overlap.flatten(2).any(dim=-1)


def rescore(logits: Tensor, collides: Tensor) -> Tensor:
    """Scores (B, K) with colliding modes at -inf, unless every mode of the row collides."""
    blocked = collides & ~collides.all(dim=-1, keepdim=True)
    return logits.masked_fill(blocked, float("-inf"))


def command_branch(command: Tensor, num_commands: int) -> Tensor:
    """Index (B,) int64 of a one-hot (B, C) command; a clear error if it is not one-hot."""
    if command.dim() != 2 or command.shape[1] != num_commands:
        raise ValueError(f"command: expected one-hot (B, C={num_commands}), got shape "
                         f"{tuple(command.shape)}")
    binary = (command == 0) | (command == 1)
    if not bool(binary.all()) or not bool((command.sum(dim=-1) == 1).all()):
        raise ValueError("command: every row must be one-hot [right, left, straight]")
    return command.argmax(dim=-1)


def select_plan(positions: Tensor, logits: Tensor, command: Tensor, boxes: AgentBoxes, *,
                ego_length_m: float, ego_width_m: float, ego_inflation: float,
                min_step_m: float = MIN_HEADING_STEP_M) -> tuple[Tensor, Tensor]:
    """The executed plan: command branch, collision-aware rescoring, argmax.

    Args:
        positions: (B, C, K, T, 2) plan positions of every slot [m].
        logits: (B, C, K) slot scores.
        command: (B, C) one-hot [right, left, straight].
        boxes: forecast agent boxes (``forecast_agent_boxes``).
        ego_length_m, ego_width_m: the ego's size [m]; ego_inflation scales both.
        min_step_m: see ``path_headings``.

    Returns:
        selected: (B, T, 2) positions [m]; mode: (B,) int64 chosen k within the branch.
    """
    B, C, K = positions.shape[:3]
    if logits.shape != (B, C, K):
        raise ValueError(f"logits: expected (B, C, K) = {(B, C, K)}, got {tuple(logits.shape)}")
    rows = torch.arange(B, device=positions.device)
    branch = command_branch(command, C)
    branch_positions = positions[rows, branch]  # (B, K, T, 2)
    collides = plan_collisions(branch_positions, boxes,
                               ego_length_m=ego_length_m * ego_inflation,
                               ego_width_m=ego_width_m * ego_inflation, min_step_m=min_step_m)
    mode = rescore(logits[rows, branch], collides).argmax(dim=-1)  # (B,)
    return branch_positions[rows, mode], mode

"""Hungarian matching of predicted map polylines to ground truth, with direction equivalence.

A GT polyline may be described by several point orders that are the same map element: its
reverse, for a class without a direction (a road boundary is the same line read either way; a
lane centreline is not: its order is the traffic direction), and every cyclic shift of a closed
polygon (first point = last point, e.g. a pedestrian crossing outline). The regression cost of a
(prediction, GT) pair is the smallest over the GT's equivalent orders, and the loss regresses
towards the order that achieved it, so a prediction is never pushed to flip a line it already
describes.

Costs (DETR's ``HungarianMatcher`` pattern: weighted terms, ``linear_sum_assignment`` on a
detached matrix):
    class: the sigmoid focal cost of the GT class, pos - neg (`matcher.focal_class_cost`, the
        detector's);
    points: mean over points of the L1 distance of ROI-normalised coordinates (x / roi_x,
        y / roi_y), minimised over the GT's equivalent orders.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from scipy.optimize import linear_sum_assignment
from torch import Tensor

from stabledrive.training.perception.matcher import focal_class_cost

#: A polyline is closed when its first and last points are this close [m].
CLOSED_TOLERANCE_M = 1e-3


def polyline_orders(points: Tensor, direction_free: Tensor,
                    closed_tolerance_m: float = CLOSED_TOLERANCE_M) -> tuple[Tensor, Tensor]:
    """Every point order that describes the same polyline.

    Order s = d * (N - 1) + k: direction d (0 as given, 1 reversed), cyclic shift k of the
    N - 1 distinct points of a closed polyline (its repeated end point re-appended). An open
    polyline has only k = 0; a directed class only d = 0.

    Args:
        points: (G, N, 2) polylines [m].
        direction_free: (G,) bool the polyline's class has no direction.
        closed_tolerance_m: first-to-last distance below which a polyline is closed [m].

    Returns:
        orders: (G, S, N, 2) with S = 2 (N - 1) (invalid orders repeat the given one);
        valid: (G, S) bool.
    """
    G, N, _ = points.shape
    S = 2 * (N - 1)
    closed = (points[:, 0] - points[:, -1]).norm(dim=-1) <= closed_tolerance_m  # (G,)
    shifts = torch.arange(N - 1, device=points.device)
    # Closed: cyclic shifts of the distinct points; index (k + i) mod (N - 1) for point i.
    ring = points[:, :-1]  # (G, N-1, 2)
    index = (shifts[:, None] + shifts[None, :]) % (N - 1)  # (N-1 shifts, N-1 points)
    forward = ring[:, index]  # (G, N-1, N-1, 2)
    backward = ring.flip(1)[:, index]
    rolled = torch.cat([forward, backward], dim=1)  # (G, S, N-1, 2)
    rolled = torch.cat([rolled, rolled[:, :, :1]], dim=2)  # (G, S, N, 2) re-close
    # Open: the given order and its reverse, other slots repeat the given order.
    open_orders = points[:, None].expand(G, S, N, 2).clone()
    open_orders[:, N - 1] = points.flip(1)
    orders = torch.where(closed[:, None, None, None], rolled, open_orders)
    slot = torch.arange(S, device=points.device)
    is_reversed = slot >= N - 1
    is_shift = slot % (N - 1) != 0
    valid = (~is_reversed | direction_free[:, None]) & (~is_shift | closed[:, None])
    return orders, valid


def normalise_points(points: Tensor, roi_m: tuple[float, float]) -> Tensor:
    """Points (..., 2) [m] divided by the ROI extent (x, y), so both axes weigh alike."""
    return points / points.new_tensor(roi_m)


def points_cost(pred_points: Tensor, orders: Tensor, valid: Tensor, roi_m: tuple[float, float]
                ) -> tuple[Tensor, Tensor]:
    """Mean per-point L1 distance of normalised coordinates, minimised over the GT orders.

    Args:
        pred_points: (Q, N, 2) predicted polylines [m].
        orders: (G, S, N, 2) and valid (G, S) from ``polyline_orders``.
        roi_m: (x, y) ROI extent [m].

    Returns:
        cost: (Q, G); best_order: (Q, G) int64 index s of the minimising order.
    """
    p = normalise_points(pred_points, roi_m)  # (Q, N, 2)
    g = normalise_points(orders, roi_m)  # (G, S, N, 2)
    distance = (p[:, None, None] - g[None]).abs().sum(-1).mean(-1)  # (Q, G, S)
    distance = distance.masked_fill(~valid[None], float("inf"))
    return distance.min(dim=-1)


@dataclass(frozen=True)
class MapMatch:
    """The assignment of one batch row.

    Attributes:
        prediction: (G',) int64 matched query indices.
        target: (G',) int64 matched GT indices (every real GT when G <= Q).
        order: (G',) int64 the GT point order the prediction is regressed to.
        target_points: (G', N, 2) the matched GT polylines in that order [m].
    """

    prediction: Tensor
    target: Tensor
    order: Tensor
    target_points: Tensor


class MapHungarianMatcher:
    """One-to-one matching of map queries to GT polylines (cost terms weighted as named).

    Args:
        class_weight: weight of the focal class cost.
        points_weight: weight of the normalised L1 points cost (10 in SparseDrive).
        roi_m: (x, y) ROI extent used to normalise coordinates [m].
        alpha, gamma: focal parameters of the class cost.
    """

    def __init__(self, class_weight: float = 1.0, points_weight: float = 10.0,
                 roi_m: tuple[float, float] = (30.0, 60.0), alpha: float = 0.25,
                 gamma: float = 2.0) -> None:
        self.class_weight = class_weight
        self.points_weight = points_weight
        self.roi_m = roi_m
        self.alpha = alpha
        self.gamma = gamma

    @torch.no_grad()
    def __call__(self, logits: Tensor, points: Tensor, target_points: Tensor,
                 target_labels: Tensor, target_mask: Tensor, direction_free: Tensor
                 ) -> list[MapMatch]:
        """Match every batch row.

        Args:
            logits: (B, Q, C) class logits.
            points: (B, Q, N, 2) predicted polylines [m].
            target_points: (B, G, N, 2) GT polylines [m].
            target_labels: (B, G) int64 GT classes.
            target_mask: (B, G) bool real GT.
            direction_free: (C,) bool classes without a direction.

        Returns:
            One ``MapMatch`` per row.
        """
        matches = []
        for b in range(logits.shape[0]):
            rows = target_mask[b].nonzero().squeeze(-1)
            gt_points, gt_labels = target_points[b, rows], target_labels[b, rows]
            empty = torch.zeros(0, dtype=torch.int64, device=logits.device)
            if not len(rows):
                matches.append(MapMatch(empty, empty, empty, target_points[b, :0]))
                continue
            orders, valid = polyline_orders(gt_points, direction_free[gt_labels])
            cost_points, best = points_cost(points[b], orders, valid, self.roi_m)
            cost = self.points_weight * cost_points + self.class_weight * focal_class_cost(
                logits[b], gt_labels, self.alpha, self.gamma)
            pred_index, gt_index = linear_sum_assignment(cost.cpu().double().numpy())
            pred_t = torch.as_tensor(pred_index, dtype=torch.int64, device=logits.device)
            gt_t = torch.as_tensor(gt_index, dtype=torch.int64, device=logits.device)
            order = best[pred_t, gt_t]
            matches.append(MapMatch(prediction=pred_t, target=rows[gt_t], order=order,
                                    target_points=orders[gt_t, order]))
        return matches

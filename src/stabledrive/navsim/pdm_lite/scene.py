"""What the pdm-lite score (unofficial NAVSIM-like terms) scores a plan against, at 10 Hz.

* the ego: a plan (lidar-origin positions at given times, current lidar frame) with the ego's
  past positions becomes a path through past, present and plan (:func:`_geometric_path`),
  sampled every ``step_s``, turned into rear-axle states with headings from the path
  (:mod:`stabledrive.navsim.tracking`) and, optionally, tracked by a kinematic bicycle;
* the other road users: their current boxes and future centres (keyframes, with masks),
  interpolated linearly in time, headings from their path (the annotated yaw while they
  stand), speed from their displacement.

Frames: the current lidar frame (x right, y forward, metres; yaw counter-clockwise from +x, so
straight ahead is pi/2). Times: seconds from the current sample.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from stabledrive.geometry import box_corners, wrap_angle
from stabledrive.navsim.tracking import (EgoStates, TrackingConfig, rear_axle_poses,
                                         states_from_poses, track_states)

Array = NDArray[np.float64]

#: Ego heading of the current lidar frame (the car faces +y).
FORWARD_HEADING = np.pi / 2


@dataclass(frozen=True)
class LiteAgents:
    """Other road users at the scoring samples (A agents, S samples), current lidar frame.

    Attributes:
        xy: (A, S, 2) float64 box centres [m].
        heading: (A, S) float64 [rad].
        speed: (A, S) float64 [m/s].
        valid: (A, S) bool the agent is known at that time.
        length: (A,) float64 [m]; width: (A,) float64 [m].
        is_agent: (A,) bool vehicle / pedestrian / cyclist (a collision scores 0) rather than a
            static object (scores 0.5), as nuPlan's ``AGENT_TYPES``.
    """

    xy: Array
    heading: Array
    speed: Array
    valid: NDArray[np.bool_]
    length: Array
    width: Array
    is_agent: NDArray[np.bool_]

    @property
    def num_agents(self) -> int:
        return int(self.length.shape[0])

    def corners(self) -> Array:
        """(A, S, 4, 2) box corners, counter-clockwise from front-left."""
        return box_corners(self.xy, self.length[:, None], self.width[:, None], self.heading)


def agents_at_steps(xy: Array, yaw: Array, size: Array, future_xy: Array,
                    future_mask: NDArray[np.bool_], is_agent: NDArray[np.bool_],
                    keyframe_times_s: Array, step_s: float, num_steps: int,
                    min_moving_speed_mps: float = 0.5) -> LiteAgents:
    """Agents (of one sample, or of several with their own keyframe times) at ``num_steps``
    samples every ``step_s`` from now.

    Centres are interpolated linearly in time between keyframes; the heading of a sample is the
    direction of its keyframe segment while the agent moves, else the last one (the annotated
    yaw at first), turned by pi when the agent backs up; the speed is the segment's.

    Args:
        xy: (A, 2) current centres [m]; yaw: (A,) current yaw [rad]; size: (A, >=2) length,
            width [m].
        future_xy: (A, T, 2) centres at the next T keyframes [m].
        future_mask: (A, T) bool.
        is_agent: (A,) bool (see :class:`LiteAgents`).
        keyframe_times_s: (T,) increasing times of the next T keyframes after now [s], or
            (A, T) for each agent its own.
        step_s: sample spacing [s].
        num_steps: S; the last sample must not lie beyond the last keyframe.
        min_moving_speed_mps: below this speed the heading is held [m/s].
    """
    xy, yaw, size = (np.asarray(v, np.float64) for v in (xy, yaw, size))
    future_xy, future_mask = np.asarray(future_xy, np.float64), np.asarray(future_mask, bool)
    A, T = future_mask.shape
    given = np.asarray(keyframe_times_s, np.float64)
    if given.shape not in ((T,), (A, T)):
        raise ValueError(f"agents_at_steps: keyframe_times_s must be ({T},) or ({A}, {T}), "
                         f"got shape {given.shape}")
    knot_times = np.concatenate([np.zeros((A, 1)), np.broadcast_to(given, (A, T))], axis=1)
    if not (np.diff(knot_times, axis=1) > 0).all():
        raise ValueError(f"agents_at_steps: keyframe_times_s must be increasing and positive, "
                         f"got {given}")
    times = step_s * np.arange(num_steps)
    if A and times[-1] > knot_times[:, -1].min() + 1e-9:
        raise ValueError(f"agents_at_steps: {num_steps} samples of {step_s} s exceed the "
                         f"agent futures ({knot_times[:, -1].min():.2f} s)")
    knots = np.concatenate([xy[:, None], future_xy], axis=1)  # (A, T+1, 2)
    knot_valid = np.concatenate([np.ones((A, 1), bool), future_mask], axis=1)
    segment = knots[:, 1:] - knots[:, :-1]  # (A, T, 2)
    segment_valid = knot_valid[:, 1:] & knot_valid[:, :-1]
    segment_speed = np.where(segment_valid, np.linalg.norm(segment, axis=-1)
                             / np.diff(knot_times, axis=1), 0.0)
    direction = np.arctan2(segment[..., 1], segment[..., 0])
    heading = np.empty((A, T))
    held = yaw.copy()
    for k in range(T):  # forward fill while standing; a reversing agent keeps its orientation
        moving = segment_valid[:, k] & (segment_speed[:, k] >= min_moving_speed_mps)
        flip = np.abs(wrap_angle(direction[:, k] - held)) > np.pi / 2
        candidate = np.where(flip, wrap_angle(direction[:, k] + np.pi), direction[:, k])
        held = np.where(moving, candidate, held)
        heading[:, k] = held
    # The keyframe segment of each sample: the last knot at or before it (searchsorted right).
    # Knot k is reached from the first sample at or after it on: those first samples are
    # counted per agent and summed up along the samples.
    first = np.searchsorted(times, knot_times, side="left")  # (A, T + 1) in 0 .. S
    starts = np.bincount((np.arange(A)[:, None] * (num_steps + 1) + first).ravel(),
                         minlength=A * (num_steps + 1)).reshape(A, num_steps + 1)
    reached = np.cumsum(starts[:, :num_steps], axis=1)
    seg = np.clip(reached - 1, 0, T - 1)
    # Gathers through flat indices into the raveled (A, T) and (A, T + 1) arrays (np.take:
    # rows of (A * T, 2) arrays too, far faster than 2-d fancy indexing).
    of_segment = np.arange(A)[:, None] * T + seg  # (A, S)
    of_knot = of_segment + np.arange(A)[:, None]  # knot ``seg`` of each agent's T + 1
    start_time = knot_times.ravel()[of_knot]
    fraction = (times - start_time) / (knot_times.ravel()[of_knot + 1] - start_time)
    positions = np.take(knots.reshape(-1, 2), of_knot, axis=0) \
        + fraction[..., None] * np.take(segment.reshape(-1, 2), of_segment, axis=0)
    # np.isclose's test (atol 1e-8, rtol 1e-5) written out.
    at_start = np.abs(fraction) <= 1e-8
    at_end = np.abs(fraction - 1.0) <= 1e-8 + 1e-5
    valid = (segment_valid.ravel()[of_segment] | (at_start & knot_valid.ravel()[of_knot])
             | (at_end & knot_valid.ravel()[of_knot + 1]))
    return LiteAgents(positions, heading.ravel()[of_segment], segment_speed.ravel()[of_segment],
                      valid, size[:, 0].copy(), size[:, 1].copy(), np.asarray(is_agent, bool))


def _geometric_path(knots: Array, knot_times: Array, times: Array) -> Array:
    """Positions at ``times`` on a path through ``knots`` (K, 2) reached at ``knot_times``.

    The shape of the path is a natural cubic spline in chord length and the distance along it
    a monotone (PCHIP) function of time: keyframe timing jitter then changes the speed profile
    but not the geometry, a stop stays a stop (no spline ringing drives the ego back and
    forth), and headings do not swing while the ego stands.
    """
    chord = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(knots, axis=0), axis=1))])
    distance = _hermite(knot_times, chord[:, None], _pchip_slopes(knot_times, chord[:, None]),
                        times)[:, 0]
    distinct = np.concatenate([[True], np.diff(chord) > 1e-6])
    if distinct.sum() < 2:
        return np.repeat(knots[:1], len(times), axis=0)
    if distinct.sum() == 2:  # a straight segment
        points, lengths = knots[distinct], chord[distinct]
        return points[0] + (distance / lengths[1])[:, None] * (points[1] - points[0])
    x, y = chord[distinct], knots[distinct]
    return _hermite(x, y, _natural_spline_slopes(x, y), distance)


# The interpolants of the ego path are written out in numpy rather than built as scipy
# objects (whose construction costs ~1 ms per plan): the formulas are scipy's
# (``PchipInterpolator``, ``CubicSpline(bc_type="natural")``, ``PPoly`` evaluation, extrapolating
# with the end pieces), so PCHIP agrees bit for bit and the spline to rounding (scipy solves its
# tridiagonal system with LAPACK, this with the Thomas algorithm).

def _pchip_slopes(x: Array, y: Array) -> Array:
    """PCHIP knot derivatives (K, D) of values y (K, D) at increasing x (K,) (scipy's)."""
    h = np.diff(x)[:, None]
    m = np.diff(y, axis=0) / h
    if len(x) == 2:
        return np.concatenate([m, m])
    sign = np.sign(m)
    flat = (sign[1:] != sign[:-1]) | (m[1:] == 0) | (m[:-1] == 0)
    w1 = 2 * h[1:] + h[:-1]
    w2 = h[1:] + 2 * h[:-1]
    with np.errstate(divide="ignore", invalid="ignore"):
        harmonic = (w1 / m[:-1] + w2 / m[1:]) / (w1 + w2)
        inner = np.where(flat, 0.0, 1.0 / harmonic)
    return np.concatenate([_pchip_end(h[0], h[1], m[0], m[1])[None], inner,
                           _pchip_end(h[-1], h[-2], m[-1], m[-2])[None]])


def _pchip_end(h0: Array, h1: Array, m0: Array, m1: Array) -> Array:
    """One-sided three-point end derivative, limited to preserve the shape."""
    d = ((2 * h0 + h1) * m0 - h0 * m1) / (h0 + h1)
    opposite = np.sign(d) != np.sign(m0)
    steep = (np.sign(m0) != np.sign(m1)) & (np.abs(d) > 3.0 * np.abs(m0))
    return np.where(opposite, 0.0, np.where(steep, 3.0 * m0, d))


def _natural_spline_slopes(x: Array, y: Array) -> Array:
    """Knot derivatives (K, D) of the natural cubic spline through y (K, D) at x (K,)."""
    n = len(x)
    dx = np.diff(x)
    slope = np.diff(y, axis=0) / dx[:, None]
    lower, diagonal, upper = np.zeros(n), np.empty(n), np.zeros(n)  # row i: (i, i-1/i/i+1)
    rhs = np.empty_like(y)
    diagonal[1:-1] = 2 * (dx[:-1] + dx[1:])
    upper[1:-1] = dx[:-1]
    lower[1:-1] = dx[1:]
    rhs[1:-1] = 3 * (dx[1:, None] * slope[:-1] + dx[:-1, None] * slope[1:])
    diagonal[0], upper[0], rhs[0] = 2 * dx[0], dx[0], 3 * (y[1] - y[0])
    diagonal[-1], lower[-1], rhs[-1] = 2 * dx[-1], dx[-1], 3 * (y[-1] - y[-2])
    # The sweeps run on Python floats (the same IEEE operations as on numpy scalars, without
    # their per-operation overhead; a plan has ~15 knots).
    low, diag, up, r = lower.tolist(), diagonal.tolist(), upper.tolist(), rhs.tolist()
    for i in range(1, n):  # forward elimination (diagonally dominant: no pivoting)
        factor = low[i] / diag[i - 1]
        diag[i] -= factor * up[i - 1]
        r[i] = [a - factor * b for a, b in zip(r[i], r[i - 1])]
    out: list[list[float]] = [[] for _ in range(n)]
    out[-1] = [a / diag[-1] for a in r[-1]]
    for i in range(n - 2, -1, -1):
        out[i] = [(a - up[i] * b) / diag[i] for a, b in zip(r[i], out[i + 1])]
    return np.asarray(out, dtype=y.dtype).reshape(y.shape)


def _hermite(x: Array, y: Array, slopes: Array, at: Array) -> Array:
    """The piecewise cubic Hermite interpolant (values y (K, D), derivatives ``slopes`` at
    increasing x (K,)) at ``at`` (Q,), the end pieces extended beyond the knots: (Q, D)."""
    dx = np.diff(x)[:, None]
    slope = np.diff(y, axis=0) / dx
    t = (slopes[:-1] + slopes[1:] - 2 * slope) / dx
    c0, c1, c2, c3 = t / dx, (slope - slopes[:-1]) / dx - t, slopes[:-1], y[:-1]
    piece = np.clip(np.searchsorted(x, at, side="right") - 1, 0, len(x) - 2)
    s = (at - x[piece])[:, None]
    return c3[piece] + c2[piece] * s + c1[piece] * (s * s) + c0[piece] * (s * s * s)


def lidar_path(plan: Array, plan_times_s: Array, history_xy: Array, history_times_s: Array,
               history_mask: NDArray[np.bool_], horizon_s: float, step_s: float
               ) -> tuple[Array, int]:
    """The lidar origin's path through past, present and plan every ``step_s`` (see
    :func:`ego_states_from_plan` for the arguments): (S, 2) positions [m] from the first
    sample after the earliest usable past position to ``horizon_s``, and the number of samples
    before t = 0."""
    plan = np.asarray(plan, np.float64)
    plan_times = np.asarray(plan_times_s, np.float64)
    if plan.ndim != 2 or plan.shape[1] != 2 or plan_times.shape != plan.shape[:1]:
        raise ValueError(f"plan: expected (T, 2) positions and (T,) times, got {plan.shape} "
                         f"and {plan_times.shape}")
    if not len(plan) or plan_times[-1] < horizon_s - 0.25:
        reach = plan_times[-1] if len(plan) else 0.0
        raise ValueError(f"plan: pdm-lite scores {horizon_s} s; this plan reaches {reach:.2f} s "
                         f"({len(plan)} steps)")
    mask = np.asarray(history_mask, bool)
    past = int(np.argmin(mask)) if not mask.all() else len(mask)  # leading valid run
    knots = np.concatenate([np.asarray(history_xy, np.float64)[:past][::-1], np.zeros((1, 2)),
                            plan])
    knot_times = np.concatenate([np.asarray(history_times_s, np.float64)[:past][::-1], [0.0],
                                 plan_times])
    if not (np.diff(knot_times) > 0).all():
        raise ValueError(f"ego path: knot times must increase, got {knot_times}")
    history_samples = int(np.floor(-knot_times[0] / step_s + 1e-9))
    times = step_s * np.arange(-history_samples, int(round(horizon_s / step_s)) + 1)
    return _geometric_path(knots, knot_times, times), history_samples


def ego_states_from_plan(plan: Array, plan_times_s: Array, history_xy: Array,
                         history_times_s: Array, history_mask: NDArray[np.bool_],
                         horizon_s: float, step_s: float, rear_axle_to_lidar_m: float,
                         min_moving_speed_mps: float = 0.2,
                         tracking: TrackingConfig | None = None) -> tuple[EgoStates, int]:
    """Rear-axle states of a plan, every ``step_s`` from the earliest usable past position
    to ``horizon_s``.

    Args:
        plan: (T, 2) lidar-origin positions [m].
        plan_times_s: (T,) increasing times at which the plan reaches them [s]; the last must
            reach ``horizon_s`` (a quarter second short is extrapolated).
        history_xy: (Hh, 2) past lidar-origin positions, index 0 the latest [m].
        history_times_s: (Hh,) their (negative) times [s].
        history_mask: (Hh,) bool; the leading run of valid entries is used.
        horizon_s, step_s: scored horizon and output spacing [s].
        rear_axle_to_lidar_m: the lidar sits this far ahead of the rear axle [m].
        min_moving_speed_mps: headings are held below this speed [m/s].
        tracking: when given, the future part is what a kinematic bicycle following it does.

    Returns:
        (states on the grid ``k * step_s`` from the first one after the earliest usable past
        position to ``horizon_s``, the number of samples before t = 0).
    """
    path = lidar_path(plan, plan_times_s, history_xy, history_times_s, history_mask, horizon_s,
                      step_s)
    return states_of_paths([path], step_s, rear_axle_to_lidar_m, min_moving_speed_mps,
                           tracking)[0]


def states_of_paths(paths: Sequence[tuple[Array, int]], step_s: float,
                    rear_axle_to_lidar_m: float, min_moving_speed_mps: float = 0.2,
                    tracking: TrackingConfig | None = None) -> list[tuple[EgoStates, int]]:
    """Rear-axle states of lidar paths (:func:`lidar_path`: (S_i, 2) positions every ``step_s``
    and the samples before t = 0), paths of equal length differentiated together."""
    out: list[tuple[EgoStates, int] | None] = [None] * len(paths)
    lengths = np.asarray([len(xy) for xy, _ in paths])
    for length in np.unique(lengths):
        rows = np.nonzero(lengths == length)[0]
        lidar_xy = np.stack([paths[r][0] for r in rows])  # (k, S, 2)
        # The heading is the lidar path's tangent (no rear-axle fixed point): the rear-axle
        # tangent depends on the path's curvature, whose derivative jumps at every knot of a
        # cubic spline, and its second time derivative (the yaw acceleration bound) would see
        # spikes. The heading error this leaves is atan(offset * curvature), 2.7 deg on a
        # 20 m radius.
        rear, heading = rear_axle_poses(lidar_xy, step_s, rear_axle_to_lidar_m, FORWARD_HEADING,
                                        min_moving_speed_mps, iterations=0)
        states = states_from_poses(rear, heading, step_s)
        for j, r in enumerate(rows):
            history_samples = paths[r][1]
            one = EgoStates(states.xy[j], states.heading[j], states.velocity[j],
                            states.acceleration[j], step_s)
            out[r] = (one if tracking is None else _tracked(one, history_samples, tracking),
                      history_samples)
    return [item for item in out if item is not None]


def _tracked(states: EgoStates, history_samples: int, tracking: TrackingConfig) -> EgoStates:
    """The states with their future part replaced by what the tracked bicycle does."""
    future = track_states(states.slice_steps(history_samples), tracking)
    past_states = states.slice_steps(0, history_samples)
    return EgoStates(np.concatenate([past_states.xy, future.xy], axis=-2),
                     np.concatenate([past_states.heading, future.heading], axis=-1),
                     np.concatenate([past_states.velocity, future.velocity], axis=-2),
                     np.concatenate([past_states.acceleration, future.acceleration], axis=-2),
                     states.step_s)


def footprint_centers(states: EgoStates, rear_axle_to_center_m: float) -> Array:
    """(..., S, 2) centres of the ego box, ``rear_axle_to_center_m`` ahead of the rear axle."""
    return states.xy + rear_axle_to_center_m * np.stack(
        [np.cos(states.heading), np.sin(states.heading)], axis=-1)


def progress_path(expert_plan: Array, lidar_to_center_m: float, extension_m: float = 100.0
                  ) -> Array:
    """The line ego progress is measured along: the expert's box-centre path, extended.

    NAVSIM measures progress along the route centerline; pdm-lite has no route, so it uses
    the logged expert's path (its keyframes from the current position, box centres),
    continued straight for ``extension_m`` so plans that go farther still count.

    Args:
        expert_plan: (T, 2) the expert's lidar-origin positions [m] (all the valid steps).
        lidar_to_center_m: box centre ahead of the lidar [m].
        extension_m: straight continuation beyond the last point [m].

    Returns:
        (M, 2) float64 polyline [m].
    """
    points = np.concatenate([np.zeros((1, 2)), np.asarray(expert_plan, np.float64)])
    step = np.diff(points, axis=0)
    moved = np.linalg.norm(step, axis=-1) > 0.05
    keep = np.concatenate([[True], moved])
    points = points[keep]
    if len(points) < 2:
        direction = np.array([np.cos(FORWARD_HEADING), np.sin(FORWARD_HEADING)])
        headings = np.full(1, FORWARD_HEADING)
    else:
        segment = np.diff(points, axis=0)
        headings = np.arctan2(segment[:, 1], segment[:, 0])
        headings = np.concatenate([headings[:1], headings])
        direction = segment[-1] / np.linalg.norm(segment[-1])
    centers = points + lidar_to_center_m * np.stack([np.cos(headings), np.sin(headings)], -1)
    return np.concatenate([centers, centers[-1:] + extension_m * direction[None]])

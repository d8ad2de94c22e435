"""Ego kinematics for plan scoring: headings along a path, rear-axle states, and a kinematic
bicycle model driven by a tracking controller.

A plan is a path of the lidar origin; NAVSIM-style scoring wants the states of the rear axle (the
kinematic bicycle's reference point) with heading, body-frame velocity and acceleration. Two ways
produce them from a densely sampled path:

* :func:`states_from_poses` differentiates the path itself (the pdm-lite default: the plan as
  drawn, interpolated);
* :func:`track_states` lets a kinematic bicycle (rear-axle reference, first-order lags on
  acceleration and steering, as NAVSIM's simulator) follow the path with a tracking controller,
  so only motions a car can make are scored (NAVSIM uses an LQR tracker; ours is a simpler
  feed-forward + feedback law, see :class:`TrackingConfig`).

Frames: any planar frame (pdm-lite uses the current lidar frame: x right, y forward); headings
counter-clockwise from +x [rad]; body frame = (longitudinal along the heading, lateral to its
left).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from stabledrive.geometry import wrap_angle

Array = NDArray[np.float64]

#: nuScenes LIDAR_TOP sits this far ahead of the rear-axle centre (the ego frame origin) on the
#: Boston car (0.944 m); the Singapore car's is 0.986 m (calibrated_sensor of v1.0-mini).
NUSCENES_REAR_AXLE_TO_LIDAR_M = 0.94
#: Renault Zoe wheel base [m] (the nuScenes ego), used by the bicycle model.
NUSCENES_WHEEL_BASE_M = 2.588


@dataclass(frozen=True)
class EgoStates:
    """Rear-axle states along a trajectory sampled every ``step_s`` (S samples).

    Attributes:
        xy: (..., S, 2) float64 rear-axle positions [m].
        heading: (..., S) float64 heading [rad].
        velocity: (..., S, 2) float64 body-frame velocity (longitudinal, lateral) [m/s].
        acceleration: (..., S, 2) float64 body-frame acceleration (longitudinal, lateral)
            [m/s^2]; the lateral part includes the centripetal term.
        step_s: sample spacing [s].
    """

    xy: Array
    heading: Array
    velocity: Array
    acceleration: Array
    step_s: float

    @property
    def speed(self) -> Array:
        """(..., S) float64 |velocity| [m/s]."""
        return np.hypot(self.velocity[..., 0], self.velocity[..., 1])

    @property
    def num_steps(self) -> int:
        return int(self.heading.shape[-1])

    def slice_steps(self, start: int, stop: int | None = None) -> "EgoStates":
        """The states of samples ``start:stop``."""
        window = slice(start, stop)
        return EgoStates(self.xy[..., window, :], self.heading[..., window],
                         self.velocity[..., window, :], self.acceleration[..., window, :],
                         self.step_s)


def _unit(heading: Array) -> Array:
    return np.stack([np.cos(heading), np.sin(heading)], axis=-1)


def path_headings(xy: Array, step_s: float, fallback_heading: float | Array,
                  min_speed_mps: float = 0.2) -> Array:
    """Heading along a time-sampled path: the direction of motion, held while (nearly) stopped.

    The direction is the central difference of the path (one-sided at the ends). Where the
    speed is below ``min_speed_mps`` the direction is noise, so the heading of the nearest
    earlier moving sample is kept; samples before the first moving one take the first moving
    heading, and a path that never moves gets ``fallback_heading``.

    Args:
        xy: (..., S, 2) float positions [m], S >= 2.
        step_s: sample spacing [s].
        fallback_heading: heading of a path that never moves, scalar or (...,) [rad].
        min_speed_mps: speed below which the ego counts as stopped [m/s].

    Returns:
        (..., S) float64 heading [rad].
    """
    xy = np.asarray(xy, dtype=np.float64)
    if xy.ndim < 2 or xy.shape[-1] != 2 or xy.shape[-2] < 2:
        raise ValueError(f"path_headings: xy must be (..., S >= 2, 2), got shape {xy.shape}")
    velocity = np.gradient(xy, step_s, axis=-2)  # (..., S, 2)
    raw = np.arctan2(velocity[..., 1], velocity[..., 0])
    moving = np.hypot(velocity[..., 0], velocity[..., 1]) >= min_speed_mps  # (..., S)
    fallback = np.broadcast_to(np.asarray(fallback_heading, dtype=np.float64), raw.shape[:-1])
    # The first moving heading seeds the samples before it (fallback if none moves).
    first = np.argmax(moving, axis=-1)
    seed = np.take_along_axis(raw, first[..., None], axis=-1)[..., 0]
    held = np.where(moving.any(axis=-1), seed, fallback)
    out = np.empty_like(raw)
    for s in range(raw.shape[-1]):  # S is a few dozen: a plain forward fill
        held = np.where(moving[..., s], raw[..., s], held)
        out[..., s] = held
    return out


def rear_axle_from_reference(reference_xy: Array, heading: Array,
                             rear_axle_to_reference_m: float) -> Array:
    """Rear-axle positions (..., S, 2) of a body whose reference point (e.g. the lidar) sits
    ``rear_axle_to_reference_m`` ahead of the rear axle along the heading (..., S)."""
    return np.asarray(reference_xy, np.float64) - rear_axle_to_reference_m * _unit(heading)


def reference_from_rear_axle(rear_axle_xy: Array, heading: Array,
                             rear_axle_to_reference_m: float) -> Array:
    """The inverse of :func:`rear_axle_from_reference`."""
    return np.asarray(rear_axle_xy, np.float64) + rear_axle_to_reference_m * _unit(heading)


def rear_axle_poses(reference_xy: Array, step_s: float, rear_axle_to_reference_m: float,
                    fallback_heading: float | Array, min_speed_mps: float = 0.2,
                    iterations: int = 4, first_heading: float | None = None
                    ) -> tuple[Array, Array]:
    """Rear-axle path and headings of a body whose reference point follows ``reference_xy``.

    A car's heading is the direction of motion of its rear axle (kinematic bicycle), not of a
    point ahead of it; in a turn the two differ. Starting from the reference path's headings,
    the rear axle is placed behind the reference point and the heading re-read from the rear
    axle's path, a few times (a fixed point; each pass shrinks the heading error by about
    offset / turn radius). ``reference_from_rear_axle`` of the result gives ``reference_xy``
    back exactly.

    Args:
        reference_xy: (..., S, 2) float reference-point positions [m].
        step_s: sample spacing [s].
        rear_axle_to_reference_m: reference point ahead of the rear axle [m] (0: the reference
            is the rear axle).
        fallback_heading: heading while the path never moves [rad] (see :func:`path_headings`).
        min_speed_mps: stopped-speed threshold of :func:`path_headings` [m/s].
        iterations: fixed-point passes.
        first_heading: the heading at sample 0 when it is known (a plan starting at the
            current pose), instead of the one-sided difference there [rad].

    Returns:
        (rear-axle xy (..., S, 2), heading (..., S)) float64.
    """
    reference_xy = np.asarray(reference_xy, dtype=np.float64)

    def headings(path: Array) -> Array:
        out = path_headings(path, step_s, fallback_heading, min_speed_mps)
        if first_heading is not None:
            out[..., 0] = first_heading
        return out

    heading = headings(reference_xy)
    for _ in range(iterations if rear_axle_to_reference_m else 0):  # 0: the reference tangent
        rear = rear_axle_from_reference(reference_xy, heading, rear_axle_to_reference_m)
        heading = headings(rear)
    return rear_axle_from_reference(reference_xy, heading, rear_axle_to_reference_m), heading


def states_from_poses(xy: Array, heading: Array, step_s: float) -> EgoStates:
    """States of a sampled rear-axle path by finite differences (second order, np.gradient).

    Args:
        xy: (..., S, 2) float rear-axle positions [m], S >= 3.
        heading: (..., S) float heading [rad].
        step_s: sample spacing [s].
    """
    xy = np.asarray(xy, dtype=np.float64)
    heading = np.asarray(heading, dtype=np.float64)
    if xy.shape[-2] < 3:
        raise ValueError(f"states_from_poses: need at least 3 samples, got shape {xy.shape}")
    velocity = np.gradient(xy, step_s, axis=-2)
    acceleration = np.gradient(velocity, step_s, axis=-2)
    return EgoStates(xy, heading, _to_body(velocity, heading), _to_body(acceleration, heading),
                     step_s)


def _to_body(vector: Array, heading: Array) -> Array:
    forward, left = _unit(heading), _unit(heading + np.pi / 2)
    return np.stack([(vector * forward).sum(-1), (vector * left).sum(-1)], axis=-1)


@dataclass(frozen=True)
class TrackingConfig:
    """Kinematic bicycle and tracking controller of :func:`track_states`.

    The bicycle (rear-axle reference) follows NAVSIM's simulator structure: first-order lags on
    the commanded acceleration and steering angle, steering clipped at ``max_steering_rad``.
    The controller: longitudinal acceleration = reference acceleration + PD on the along-track
    position and speed errors; curvature = reference curvature - k_e * lateral error -
    k_h * heading error, with (k_e, k_h) critically damped over ``lateral_settling_length_m``
    of travel (a spatial, speed-independent response).

    Attributes:
        wheel_base_m: rear to front axle [m].
        max_steering_rad: steering angle limit [rad].
        acceleration_time_constant_s: lag of the acceleration command [s].
        steering_time_constant_s: lag of the steering command [s].
        position_gain: along-track position error gain [1/s^2].
        speed_gain: speed error gain [1/s].
        lateral_settling_length_m: distance over which lateral errors decay [m].
        max_acceleration_mps2, max_deceleration_mps2: physical limits of the commanded
            acceleration [m/s^2] (wide: the comfort terms, not the tracker, judge comfort).
    """

    wheel_base_m: float = NUSCENES_WHEEL_BASE_M
    max_steering_rad: float = np.pi / 3
    acceleration_time_constant_s: float = 0.2
    steering_time_constant_s: float = 0.05
    position_gain: float = 1.0
    speed_gain: float = 2.0
    lateral_settling_length_m: float = 8.0
    max_acceleration_mps2: float = 6.0
    max_deceleration_mps2: float = 10.0


def track_states(reference: EgoStates, cfg: TrackingConfig = TrackingConfig()) -> EgoStates:
    """Roll a kinematic bicycle along ``reference`` from its first state.

    Args:
        reference: (..., S) rear-axle reference states (e.g. :func:`states_from_poses` of an
            interpolated plan); the bicycle starts at its first state.
        cfg: model and controller parameters.

    Returns:
        The simulated (..., S) states at the same times: body velocity (v, 0) and acceleration
        (a, v * yaw rate).
    """
    dt = reference.step_s
    ref_speed = reference.velocity[..., 0]
    ref_yaw_rate = np.gradient(np.unwrap(reference.heading, axis=-1), dt, axis=-1)
    safe_speed = np.where(np.abs(ref_speed) > 0.1, ref_speed, np.inf)
    ref_curvature = ref_yaw_rate / safe_speed  # (..., S); 0 where the reference is ~stopped
    k_heading = 2.0 / cfg.lateral_settling_length_m
    k_lateral = 1.0 / cfg.lateral_settling_length_m ** 2
    lag_acceleration = dt / (dt + cfg.acceleration_time_constant_s)
    lag_steering = dt / (dt + cfg.steering_time_constant_s)

    S = reference.num_steps
    xy = np.empty_like(reference.xy)
    heading = np.empty_like(reference.heading)
    speed = np.empty_like(ref_speed)
    acceleration = np.empty_like(ref_speed)
    steering = np.empty_like(ref_speed)
    xy[..., 0, :], heading[..., 0] = reference.xy[..., 0, :], reference.heading[..., 0]
    speed[..., 0] = np.maximum(ref_speed[..., 0], 0.0)
    acceleration[..., 0] = reference.acceleration[..., 0, 0]
    steering[..., 0] = np.clip(np.arctan(cfg.wheel_base_m * ref_curvature[..., 0]),
                               -cfg.max_steering_rad, cfg.max_steering_rad)
    for s in range(S - 1):
        offset = xy[..., s, :] - reference.xy[..., s, :]
        forward = _unit(reference.heading[..., s])
        left = _unit(reference.heading[..., s] + np.pi / 2)
        along_error = (offset * forward).sum(-1)
        lateral_error = (offset * left).sum(-1)
        heading_error = wrap_angle(heading[..., s] - reference.heading[..., s])
        # Feed-forward of the next sample's reference (the Euler step lands there).
        command_acceleration = (reference.acceleration[..., s + 1, 0]
                                + cfg.speed_gain * (ref_speed[..., s] - speed[..., s])
                                - cfg.position_gain * along_error)
        command_acceleration = np.clip(command_acceleration, -cfg.max_deceleration_mps2,
                                       cfg.max_acceleration_mps2)
        curvature = (ref_curvature[..., s + 1] - k_lateral * lateral_error
                     - k_heading * heading_error)
        command_steering = np.clip(np.arctan(cfg.wheel_base_m * curvature),
                                   -cfg.max_steering_rad, cfg.max_steering_rad)
        acceleration[..., s + 1] = acceleration[..., s] + lag_acceleration * (
            command_acceleration - acceleration[..., s])
        steering[..., s + 1] = steering[..., s] + lag_steering * (
            command_steering - steering[..., s])
        yaw_rate = speed[..., s] * np.tan(steering[..., s + 1]) / cfg.wheel_base_m
        xy[..., s + 1, :] = xy[..., s, :] + dt * speed[..., s, None] * _unit(heading[..., s])
        heading[..., s + 1] = wrap_angle(heading[..., s] + dt * yaw_rate)
        # A car does not reverse to follow a plan: it brakes to a stop and stays there, and the
        # acceleration it reports is the one that stopped it.
        next_speed = speed[..., s] + dt * acceleration[..., s + 1]
        stopping = next_speed < 0.0
        acceleration[..., s + 1] = np.where(stopping, -speed[..., s] / dt,
                                            acceleration[..., s + 1])
        speed[..., s + 1] = np.maximum(next_speed, 0.0)
    yaw_rate = speed * np.tan(steering) / cfg.wheel_base_m
    velocity = np.stack([speed, np.zeros_like(speed)], axis=-1)
    body_acceleration = np.stack([acceleration, speed * yaw_rate], axis=-1)
    return EgoStates(xy, heading, velocity, body_acceleration, dt)

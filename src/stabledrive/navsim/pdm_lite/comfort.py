"""Comfort terms of the pdm-lite score (unofficial NAVSIM-like terms): comfort, history comfort
and two-frame extended comfort.

Thresholds and filters are NAVSIM's (verified in autonomousvision/navsim,
``navsim/planning/simulation/planner/pdm_planner/scoring/pdm_comfort_metrics.py``; nuPlan's
values): every signal is smoothed / differentiated with a Savitzky-Golay filter and must stay
strictly inside its bound at every sample:

==========================  ===============  ==========================================
signal                      bound            filter (window, polynomial order)
==========================  ===============  ==========================================
longitudinal acceleration   (-4.05, 2.40)    v1: whole series, 2 / v2: 8, 2
lateral acceleration        |a| < 4.89       as longitudinal
jerk of |acceleration|      |j| < 8.37       acceleration 8, 2; derivative v1 whole / v2 15, 2
longitudinal jerk           |j| < 4.13       as jerk
yaw rate                    |w| < 0.95       derivative of unwrapped heading 5, 2
yaw acceleration            |w'| < 1.93      second derivative 5, 3
==========================  ===============  ==========================================

Extended comfort compares two consecutive plans over their common time span: the RMS of the
difference of |acceleration| (0.7 m/s^2), jerk of |acceleration| (0.5 m/s^3), yaw rate
(0.1 rad/s) and yaw acceleration (0.1 rad/s^2) must each stay within the threshold.

States are rear-axle :class:`~stabledrive.navsim.tracking.EgoStates`; scipy is imported lazily.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from stabledrive.navsim.tracking import EgoStates

COMFORT_CHECKS = ("longitudinal_acceleration", "lateral_acceleration", "jerk",
                  "longitudinal_jerk", "yaw_acceleration", "yaw_rate")


@dataclass(frozen=True)
class ComfortBounds:
    """NAVSIM / nuPlan comfort bounds (strict inequalities)."""

    min_longitudinal_acceleration_mps2: float = -4.05
    max_longitudinal_acceleration_mps2: float = 2.40
    max_abs_lateral_acceleration_mps2: float = 4.89
    max_abs_jerk_mps3: float = 8.37
    max_abs_longitudinal_jerk_mps3: float = 4.13
    max_abs_yaw_acceleration_rps2: float = 1.93
    max_abs_yaw_rate_rps: float = 0.95


@dataclass(frozen=True)
class ExtendedComfortThresholds:
    """NAVSIM v2 two-frame extended comfort thresholds (RMS of differences, inclusive)."""

    acceleration_mps2: float = 0.7
    jerk_mps3: float = 0.5
    yaw_rate_rps: float = 0.1
    yaw_acceleration_rps2: float = 0.1


@dataclass(frozen=True)
class ComfortFilters:
    """Savitzky-Golay windows of the comfort signals (None: the whole series).

    Attributes:
        acceleration_window: window of the acceleration bounds.
        jerk_window: window of the jerk derivative.
    """

    acceleration_window: int | None
    jerk_window: int | None


#: NAVSIM v1 (PDMS) comfort filters.
V1_FILTERS = ComfortFilters(acceleration_window=None, jerk_window=None)
#: NAVSIM v2 (EPDMS history comfort) filters.
V2_FILTERS = ComfortFilters(acceleration_window=8, jerk_window=15)
#: Window of the acceleration that jerks and extended comfort differentiate (both versions).
JERK_ACCELERATION_WINDOW = 8
YAW_WINDOW = 5


@functools.lru_cache(maxsize=512)
def _savgol_operator(n: int, length: int, polynomial: int, derivative: int,
                     step_s: float) -> NDArray[np.float64]:
    """(n, n) matrix of scipy's Savitzky-Golay filter (mode "interp") on n samples.

    The filter, edge fits included, is linear in its input, so filtering is one matrix product;
    column j is the filter applied to the j-th unit vector.
    """
    from scipy.signal import savgol_filter

    operator = savgol_filter(np.eye(n), window_length=length, polyorder=polynomial,
                             deriv=derivative, delta=step_s, axis=0)
    operator.setflags(write=False)
    return operator


def _savgol(values: NDArray[np.float64], window: int | None, polynomial: int,
            derivative: int = 0, step_s: float = 1.0) -> NDArray[np.float64]:
    n = values.shape[-1]
    length = n if window is None else min(window, n)
    if length <= polynomial:
        raise ValueError(f"comfort: need more than {polynomial} samples for the filter, "
                         f"got {n}")
    return values @ _savgol_operator(n, length, polynomial, derivative, float(step_s)).T


def _yaw_derivative(states: EgoStates, derivative: int, polynomial: int) -> NDArray[np.float64]:
    return _savgol(np.unwrap(states.heading, axis=-1), YAW_WINDOW, polynomial, derivative,
                   states.step_s)


def _jerk(acceleration: NDArray[np.float64], window: int | None, step_s: float
          ) -> NDArray[np.float64]:
    smoothed = _savgol(acceleration, JERK_ACCELERATION_WINDOW, 2)
    return _savgol(smoothed, window, 2, 1, step_s)


def comfort_checks(states: EgoStates, filters: ComfortFilters,
                   bounds: ComfortBounds = ComfortBounds()) -> NDArray[np.bool_]:
    """Which of the six comfort checks (``COMFORT_CHECKS`` order) hold over the whole series.

    Args:
        states: (..., S) rear-axle states at a uniform step.
        filters: :data:`V1_FILTERS` or :data:`V2_FILTERS`.
        bounds: the bounds.

    Returns:
        (..., 6) bool.
    """
    dt = states.step_s
    longitudinal = states.acceleration[..., 0]
    magnitude = np.hypot(states.acceleration[..., 0], states.acceleration[..., 1])
    lon_filtered = _savgol(longitudinal, filters.acceleration_window, 2)
    lat_filtered = _savgol(states.acceleration[..., 1], filters.acceleration_window, 2)
    jerk = _jerk(magnitude, filters.jerk_window, dt)
    lon_jerk = _jerk(longitudinal, filters.jerk_window, dt)
    yaw_acceleration = _yaw_derivative(states, 2, 3)
    yaw_rate = _yaw_derivative(states, 1, 2)
    b = bounds
    checks = [
        (lon_filtered > b.min_longitudinal_acceleration_mps2)
        & (lon_filtered < b.max_longitudinal_acceleration_mps2),
        np.abs(lat_filtered) < b.max_abs_lateral_acceleration_mps2,
        np.abs(jerk) < b.max_abs_jerk_mps3,
        np.abs(lon_jerk) < b.max_abs_longitudinal_jerk_mps3,
        np.abs(yaw_acceleration) < b.max_abs_yaw_acceleration_rps2,
        np.abs(yaw_rate) < b.max_abs_yaw_rate_rps,
    ]
    return np.stack([c.all(axis=-1) for c in checks], axis=-1)


def extended_comfort_features(states: EgoStates) -> dict[str, NDArray[np.float64]]:
    """The four per-sample signals extended comfort compares, each (..., S)."""
    magnitude = np.hypot(states.acceleration[..., 0], states.acceleration[..., 1])
    return {
        "acceleration": _savgol(magnitude, JERK_ACCELERATION_WINDOW, 2),
        "jerk": _jerk(magnitude, 15, states.step_s),
        "yaw_rate": _yaw_derivative(states, 1, 2),
        "yaw_acceleration": _yaw_derivative(states, 2, 2),
    }


def extended_comfort(earlier: EgoStates, later: EgoStates, offset_steps: int,
                     thresholds: ExtendedComfortThresholds = ExtendedComfortThresholds()
                     ) -> bool:
    """Two-frame extended comfort of consecutive plans (NAVSIM v2).

    Args:
        earlier: (S,) states of the earlier cycle's plan, from its own start time.
        later: (S,) states of the later cycle's plan, from its own start time.
        offset_steps: the later cycle starts this many samples after the earlier one; the
            earlier plan's samples ``offset:`` are compared with the later plan's ``:-offset``.
        thresholds: RMS thresholds.

    Returns:
        True when all four RMS differences are within their thresholds.
    """
    S = earlier.num_steps
    if later.num_steps != S:
        raise ValueError(f"extended_comfort: plans have {S} and {later.num_steps} samples")
    if not 0 < offset_steps < S - 5:
        raise ValueError(f"extended_comfort: offset_steps must be in (0, {S - 5}), got "
                         f"{offset_steps}")
    first = extended_comfort_features(earlier.slice_steps(offset_steps))
    second = extended_comfort_features(later.slice_steps(0, S - offset_steps))
    limits = {"acceleration": thresholds.acceleration_mps2, "jerk": thresholds.jerk_mps3,
              "yaw_rate": thresholds.yaw_rate_rps,
              "yaw_acceleration": thresholds.yaw_acceleration_rps2}
    return all(float(np.sqrt(np.mean((first[k] - second[k]) ** 2))) <= limits[k]
               for k in limits)

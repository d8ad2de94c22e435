"""LT-nuScenes: the longitudinal-transition subset, curated from GT ego kinematics (SPEC §6).

Everything here reads only ground truth (the lidar poses of the cache), never a prediction.
The decisions where SPEC §6 and the paper are silent, all literal to the SPEC's thresholds:

Kinematics (per target, in its current lidar frame: x right, y forward)
    Forward positions y_h at steps h = -2 ... T: y_-1, y_-2 are the past lidar origins
    (``ego_history_xy[0]`` is 0.5 s ago), y_0 = 0 the present, y_1 ... y_T the GT future.
    Forward velocity v_h = (y_h - y_{h-1}) / step_s and forward acceleration
    a_h = (v_h - v_{h-1}) / step_s, both attributed to step h, for h = 0 ... T. v_0 and a_0, a_1
    use past poses (allowed: past GT), so that a transition with onset 0.5 s is detectable; a
    value whose poses are missing (the first frames of a scene) is masked, never guessed.
    ``step_s`` is the nominal 0.5 s keyframe spacing, as in the SPEC §4 motion stages and the
    upstream protocol (real keyframes are 0.40-0.60 s apart; the bundled timestamps are the
    exact ones), so no timestamp enters the curation. v is the forward component in
    the current frame (SPEC §4: v = dy/dt); for targets that survive the turning exclusion it
    is within cos(15 deg) of the along-path speed.

Motion state per step (SPEC §4 order)
    STATIONARY if |v_h| < stationary_speed; else ACCELERATING if a_h > accel_threshold, else
    DECELERATING if a_h < -accel_threshold, else CRUISING. Known iff v_h is known and (the
    step is stationary or a_h is known). Values within 1e-9 of a threshold count as equal to it
    (so exactly 0.5 m/s is not stationary, exactly 0.5 m/s^2 is not accelerating).

Runs and durations
    A run is a maximal sequence of consecutive steps with the same known state over steps
    0 ... T; an unknown step ends a run. A run's duration is its number of steps x step_s, so two
    steps last 1.0 s. The run's onset is the time of its first step: 0.0 s when the state is
    already underway at the present (step 0).

Events (the future window is steps 1 ... T; onsets are h x step_s)
    stop at h: the step before is moving (known, not stationary), step h is stationary.
    restart at h: the step before is stationary, step h is moving.
        The new speed state must hold for ``stop_restart_min_s`` within the horizon (default
        one step, i.e. no persistence: the paper qualifies only accelerations as sustained).
    sustained acceleration / deceleration: a run of that state with at least
        ``sustained_s`` of it in the future (steps >= 1); onset = the run's onset (0.0 s if it
        continues from the present, so it makes the target eligible but is no transition onset:
        the earliest scene-rule window starts at 0.5 s).
    reversal: a sustained acceleration (deceleration) run starting at h >= 1 whose preceding run
        is a deceleration (acceleration) run lasting at least ``sustained_s`` (counting the
        present step), either adjacent or separated only by cruising lasting at most
        ``reversal_max_gap_s`` (at 0.5 s sampling, a reversing acceleration often passes one
        step through the cruising band). Onset = the new run's onset.

Exclusions (evaluated first, in this order; the first rule that matches is recorded)
    turning: |heading change over the horizon| >= turn_heading_deg and displacement
        ||p_T|| >= turn_min_displacement_m. The heading change is the yaw of the lidar pose T
        steps ahead relative to the current one (the current heading is pi/2 in the current
        frame): a pose yaw, not a path direction, so it stays defined when the ego stops.
    lane_change: |x_T| >= lane_change_lateral_m and y_T >= lane_change_min_forward_m.
    no_longitudinal_event: neither rule matched and the future has no event.
    Samples without a complete T-step future are no targets (reason incomplete_future).

Scene rule
    A scene is kept iff its eligible targets jointly have stop, restart, sustained acceleration
    and sustained deceleration events and event onsets (of any type, reversals included) in each
    of the early, middle and far windows (closed intervals [s]). With the rule off, every scene
    with at least one eligible target is kept. Eligible targets of excluded scenes are listed
    with reason scene_excluded.
"""

from __future__ import annotations

import enum
import json
import math
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any, Sequence

import numpy as np
from numpy.typing import NDArray

from stabledrive.config import LTConfig, to_dict
from stabledrive.data.cache import PlanningCache
from stabledrive.data.nuscenes import DataError
from stabledrive.geometry import relative_transform, rotate_yaw, wrap_angle
from stabledrive.outputs import open_output

MANIFEST_SCHEMA = "stabledrive-lt-manifest/v1"

#: Values this close to a threshold count as equal to it (float noise of exact test values).
THRESHOLD_TOLERANCE = 1e-9


class MotionState(enum.IntEnum):
    """Per-step longitudinal motion state (the SPEC §4 phase order)."""

    STATIONARY = 0
    ACCELERATING = 1
    CRUISING = 2
    DECELERATING = 3


#: One letter per state for the manifest's compact state strings ("?" = unknown).
STATE_LETTERS = {MotionState.STATIONARY: "S", MotionState.ACCELERATING: "A",
                 MotionState.CRUISING: "C", MotionState.DECELERATING: "D"}


class EventType(str, enum.Enum):
    """Longitudinal events that make a target eligible."""

    STOP = "stop"
    RESTART = "restart"
    SUSTAINED_ACCELERATION = "sustained_acceleration"
    SUSTAINED_DECELERATION = "sustained_deceleration"
    REVERSAL = "reversal"


#: The event types a kept scene's eligible targets must jointly cover.
SCENE_RULE_EVENT_TYPES = (EventType.STOP, EventType.RESTART, EventType.SUSTAINED_ACCELERATION,
                          EventType.SUSTAINED_DECELERATION)


class TargetReason(str, enum.Enum):
    """Why a sample of the split is not a scored target (first matching rule)."""

    INCOMPLETE_FUTURE = "incomplete_future"
    TURNING = "turning"
    LANE_CHANGE = "lane_change"
    NO_LONGITUDINAL_EVENT = "no_longitudinal_event"
    SCENE_EXCLUDED = "scene_excluded"


class SceneReason(str, enum.Enum):
    """Why a scene of the split is not kept."""

    NO_ELIGIBLE_TARGETS = "no_eligible_targets"
    SCENE_RULE = "scene_rule"


def check_lt_config(cfg: LTConfig) -> None:
    """Raise ValueError naming the LTConfig field that makes no sense."""
    for name in ("step_s", "sustained_s", "stop_restart_min_s"):
        if not getattr(cfg, name) > 0:
            raise ValueError(f"LTConfig.{name} must be > 0 (got {getattr(cfg, name)})")
    for name in ("stationary_speed_mps", "accel_threshold_mps2", "turn_heading_deg",
                 "turn_min_displacement_m", "lane_change_lateral_m", "lane_change_min_forward_m",
                 "reversal_max_gap_s"):
        if not getattr(cfg, name) >= 0:
            raise ValueError(f"LTConfig.{name} must be >= 0 (got {getattr(cfg, name)})")
    for name in ("early_onset_s", "middle_onset_s", "far_onset_s"):
        window = getattr(cfg, name)
        if len(window) != 2 or not window[0] <= window[1]:
            raise ValueError(f"LTConfig.{name} must be (start_s, end_s) with start <= end "
                             f"(got {window})")


def steps_for(duration_s: float, step_s: float) -> int:
    """Number of steps whose duration (count x step_s) first reaches ``duration_s``."""
    return max(1, math.ceil(duration_s / step_s - THRESHOLD_TOLERANCE))


# ---------------------------------------------------------------------------------------------
# Per-target kinematics and events (pure functions)
# ---------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Kinematics:
    """GT longitudinal kinematics of one target at steps 0 ... T (step 0 = the present).

    Attributes:
        times_s: (T+1,) float64 h x step_s [s].
        velocity_mps: (T+1,) float64 forward velocity v_h [m/s] (0 where masked).
        velocity_mask: (T+1,) bool, v_h known.
        acceleration_mps2: (T+1,) float64 forward acceleration a_h [m/s^2] (0 where masked).
        acceleration_mask: (T+1,) bool, a_h known.
        states: (T+1,) int8 ``MotionState`` values (meaningful where ``state_mask``).
        state_mask: (T+1,) bool, the state is known.
    """

    times_s: NDArray[np.float64]
    velocity_mps: NDArray[np.float64]
    velocity_mask: NDArray[np.bool_]
    acceleration_mps2: NDArray[np.float64]
    acceleration_mask: NDArray[np.bool_]
    states: NDArray[np.int8]
    state_mask: NDArray[np.bool_]

    @property
    def stationary(self) -> NDArray[np.bool_]:
        """(T+1,) bool: the speed is known and below the stationary threshold."""
        return self.state_mask & (self.states == MotionState.STATIONARY)

    def state_string(self) -> str:
        """One letter per step 0 ... T (S/A/C/D, ? unknown), e.g. ``"?CCAADDSSSSSSS"``."""
        return "".join(STATE_LETTERS[MotionState(s)] if known else "?"
                       for s, known in zip(self.states.tolist(), self.state_mask.tolist()))


@dataclass(frozen=True)
class Event:
    """One longitudinal event of a target's future.

    Attributes:
        type: the event type.
        onset_s: time of the first step of the new state [s] (0.0: underway at the present).
        end_s: time of the last step of the new state's run [s].
    """

    type: EventType
    onset_s: float
    end_s: float

    def to_json(self) -> dict[str, Any]:
        return {"type": self.type.value, "onset_s": self.onset_s, "end_s": self.end_s}


def target_kinematics(future_xy: NDArray[np.float64], history_xy: NDArray[np.float64],
                      history_mask: NDArray[np.bool_], cfg: LTConfig = LTConfig()) -> Kinematics:
    """Forward velocity, acceleration and motion state of one target at steps 0 ... T.

    Args:
        future_xy: (T, 2) GT future lidar origins in the current frame [m], all valid.
        history_xy: (Hh, 2) past lidar origins in the current frame [m], index 0 = one step
            ago; only the first two are read.
        history_mask: (Hh,) bool, the past origin exists.
        cfg: thresholds and the step length.

    Returns:
        the ``Kinematics`` (see the module docstring for the definitions).
    """
    future_xy = np.asarray(future_xy, dtype=np.float64)
    history_xy = np.asarray(history_xy, dtype=np.float64)
    history_mask = np.asarray(history_mask, dtype=bool)
    if future_xy.ndim != 2 or future_xy.shape[1] != 2 or len(future_xy) < 1:
        raise ValueError(f"future_xy: expected shape (T, 2) with T >= 1, got {future_xy.shape}")
    if (history_xy.ndim != 2 or history_xy.shape[1] != 2
            or history_mask.shape != history_xy.shape[:1]):
        raise ValueError(f"history_xy/history_mask: expected (Hh, 2) and (Hh,), got "
                         f"{history_xy.shape} and {history_mask.shape}")
    dt = cfg.step_s
    # Forward positions at steps -2, -1, 0, 1 ... T with their validity (history may be short).
    past_y = np.zeros(2)
    past_known = np.zeros(2, dtype=bool)
    count = min(2, len(history_xy))
    past_y[:count] = history_xy[:count, 1]
    past_known[:count] = history_mask[:count]
    past_known[1] &= past_known[0]  # two steps ago is usable only through one step ago
    y = np.concatenate([past_y[::-1], [0.0], future_xy[:, 1]])  # (T+3,) steps -2 ... T
    y_known = np.concatenate([past_known[::-1], np.ones(1 + len(future_xy), dtype=bool)])
    v = np.diff(y) / dt  # (T+2,) steps -1 ... T
    v_known = y_known[1:] & y_known[:-1]
    a = np.diff(v) / dt  # (T+1,) steps 0 ... T
    a_known = v_known[1:] & v_known[:-1]
    v, v_known = v[1:], v_known[1:]  # steps 0 ... T
    v = np.where(v_known, v, 0.0)
    a = np.where(a_known, a, 0.0)

    tol = THRESHOLD_TOLERANCE
    stationary = v_known & (np.abs(v) < cfg.stationary_speed_mps - tol)
    states = np.where(a > cfg.accel_threshold_mps2 + tol, MotionState.ACCELERATING,
                      np.where(a < -cfg.accel_threshold_mps2 - tol, MotionState.DECELERATING,
                               MotionState.CRUISING))
    states = np.where(stationary, MotionState.STATIONARY, states).astype(np.int8)
    state_mask = v_known & (stationary | a_known)
    return Kinematics(times_s=np.arange(len(v)) * dt, velocity_mps=v, velocity_mask=v_known,
                      acceleration_mps2=a, acceleration_mask=a_known, states=states,
                      state_mask=state_mask)


@dataclass(frozen=True)
class _Run:
    state: MotionState
    start: int  # first step
    stop: int  # one past the last step

    @property
    def length(self) -> int:
        return self.stop - self.start


def _runs(states: NDArray[np.int8], known: NDArray[np.bool_]) -> list[_Run]:
    """Maximal runs of one known state, in step order; unknown steps end a run."""
    runs: list[_Run] = []
    start = None
    for h in range(len(states) + 1):
        ends = h == len(states) or not known[h] or (start is not None
                                                    and states[h] != states[start])
        if start is not None and ends:
            runs.append(_Run(MotionState(int(states[start])), start, h))
            start = None
        if h < len(states) and known[h] and start is None:
            start = h
    return runs


_SUSTAINED_TYPE = {MotionState.ACCELERATING: EventType.SUSTAINED_ACCELERATION,
                   MotionState.DECELERATING: EventType.SUSTAINED_DECELERATION}
_OPPOSITE = {MotionState.ACCELERATING: MotionState.DECELERATING,
             MotionState.DECELERATING: MotionState.ACCELERATING}


def detect_events(kinematics: Kinematics, cfg: LTConfig = LTConfig()) -> tuple[Event, ...]:
    """The longitudinal events of a target's future, sorted by onset then type.

    Args:
        kinematics: from ``target_kinematics``.
        cfg: thresholds (``sustained_s``, ``reversal_max_gap_s``, ``stop_restart_min_s``,
            ``step_s``).

    Returns:
        the events (see the module docstring); empty when the future has none.
    """
    dt = cfg.step_s
    sustained = steps_for(cfg.sustained_s, dt)
    persistent = steps_for(cfg.stop_restart_min_s, dt)
    max_gap = int(math.floor(cfg.reversal_max_gap_s / dt + THRESHOLD_TOLERANCE))
    known = kinematics.velocity_mask  # the speed state needs only v
    stationary = kinematics.stationary
    num_steps = len(known)
    events: list[Event] = []

    def last_step_with(flag: bool, start: int) -> int:
        h = start
        while h + 1 < num_steps and known[h + 1] and stationary[h + 1] == flag:
            h += 1
        return h

    for h in range(1, num_steps):
        if not (known[h - 1] and known[h]) or stationary[h - 1] == stationary[h]:
            continue
        last = last_step_with(bool(stationary[h]), h)
        if last - h + 1 >= persistent:
            kind = EventType.STOP if stationary[h] else EventType.RESTART
            events.append(Event(kind, h * dt, last * dt))

    runs = _runs(kinematics.states, kinematics.state_mask)
    for i, run in enumerate(runs):
        if run.state not in _SUSTAINED_TYPE or run.stop - max(run.start, 1) < sustained:
            continue
        events.append(Event(_SUSTAINED_TYPE[run.state], run.start * dt, (run.stop - 1) * dt))
        if run.start < 1 or i == 0:
            continue
        # The run before this one, looking through at most ``max_gap`` cruising steps.
        before = runs[i - 1]
        if (before.state == MotionState.CRUISING and before.stop == run.start
                and before.length <= max_gap and i >= 2):
            gap_end = before.start
            before = runs[i - 2]
        else:
            gap_end = run.start
        if (before.state == _OPPOSITE[run.state] and before.stop == gap_end
                and before.length >= sustained):
            events.append(Event(EventType.REVERSAL, run.start * dt, (run.stop - 1) * dt))
    order = list(EventType)
    return tuple(sorted(events, key=lambda e: (e.onset_s, order.index(e.type))))


def exclusion_rule(end_xy: NDArray[np.float64], heading_change_deg: float,
                   cfg: LTConfig = LTConfig()) -> TargetReason | None:
    """The first geometric exclusion a target matches (turning, then lane change), else None.

    Args:
        end_xy: (2,) GT position at the last horizon step in the current frame [m].
        heading_change_deg: heading at the last step minus the current heading [deg].
        cfg: the turning and lane-change thresholds.
    """
    x, y = (float(v) for v in np.asarray(end_xy, dtype=np.float64))
    tol = THRESHOLD_TOLERANCE
    if (abs(heading_change_deg) >= cfg.turn_heading_deg - tol
            and math.hypot(x, y) >= cfg.turn_min_displacement_m - tol):
        return TargetReason.TURNING
    if abs(x) >= cfg.lane_change_lateral_m - tol and y >= cfg.lane_change_min_forward_m - tol:
        return TargetReason.LANE_CHANGE
    return None


# ---------------------------------------------------------------------------------------------
# The scene rule
# ---------------------------------------------------------------------------------------------


def onset_windows(cfg: LTConfig) -> dict[str, tuple[float, float]]:
    """The scene rule's onset windows by name (closed intervals [s])."""
    def window(bounds: tuple[float, ...]) -> tuple[float, float]:
        low, high = bounds
        return float(low), float(high)

    return {"early": window(tuple(cfg.early_onset_s)), "middle": window(tuple(cfg.middle_onset_s)),
            "far": window(tuple(cfg.far_onset_s))}


@dataclass(frozen=True)
class SceneCoverage:
    """What a scene's eligible targets jointly cover.

    Attributes:
        event_types: the event types present (all five types counted).
        windows: names of the onset windows holding at least one event onset.
        missing_event_types: ``SCENE_RULE_EVENT_TYPES`` not present.
        missing_windows: onset windows with no onset.
    """

    event_types: tuple[EventType, ...]
    windows: tuple[str, ...]
    missing_event_types: tuple[EventType, ...]
    missing_windows: tuple[str, ...]

    @property
    def passes(self) -> bool:
        return not self.missing_event_types and not self.missing_windows

    def describe(self) -> str:
        parts = []
        if self.missing_event_types:
            parts.append("missing event types: "
                         + ", ".join(t.value for t in self.missing_event_types))
        if self.missing_windows:
            parts.append("missing onset windows: " + ", ".join(self.missing_windows))
        return "; ".join(parts) or "passes"


def scene_coverage(events_per_target: Sequence[Sequence[Event]],
                   cfg: LTConfig = LTConfig()) -> SceneCoverage:
    """Joint coverage of a scene's eligible targets' events (the SPEC §6 scene rule)."""
    events = [e for target in events_per_target for e in target]
    present = {e.type for e in events}
    tol = THRESHOLD_TOLERANCE
    windows = onset_windows(cfg)
    hit = [name for name, (lo, hi) in windows.items()
           if any(lo - tol <= e.onset_s <= hi + tol for e in events)]
    return SceneCoverage(
        event_types=tuple(t for t in EventType if t in present),
        windows=tuple(hit),
        missing_event_types=tuple(t for t in SCENE_RULE_EVENT_TYPES if t not in present),
        missing_windows=tuple(name for name in windows if name not in hit),
    )


# ---------------------------------------------------------------------------------------------
# Curation of a cache split
# ---------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class TargetResult:
    """The curation outcome of one sample of the split.

    Attributes:
        index: row in the cache.
        sample_token, scene: identifiers.
        index_in_scene: keyframe index within the scene.
        kinematics: None for samples without a complete future.
        events: the future's events (empty when none or incomplete).
        heading_change_deg: heading change over the horizon [deg] (nan if incomplete).
        end_xy: (2,) GT position at the last step [m] (nan if incomplete).
        reason: None for a scored target, else why it is not scored.
        detail: a human-readable elaboration of the reason ("" if none).
        has_preceding_cycle: the previous keyframe continues into this one in the same scene.
    """

    index: int
    sample_token: str
    scene: str
    index_in_scene: int
    kinematics: Kinematics | None
    events: tuple[Event, ...]
    heading_change_deg: float
    end_xy: NDArray[np.float64]
    reason: TargetReason | None
    detail: str = ""
    has_preceding_cycle: bool = False

    @property
    def eligible(self) -> bool:
        """A complete-future target that passes the exclusions and has an event."""
        return self.reason in (None, TargetReason.SCENE_EXCLUDED)

    def to_json(self) -> dict[str, Any]:
        kinematics = self.kinematics
        complete = kinematics is not None
        out: dict[str, Any] = {
            "sample_token": self.sample_token, "scene": self.scene,
            "index_in_scene": self.index_in_scene,
            "events": [e.to_json() for e in self.events],
            "states": kinematics.state_string() if kinematics is not None else None,
            "heading_change_deg": round(self.heading_change_deg, 4) if complete else None,
            "end_x_m": round(float(self.end_xy[0]), 4) if complete else None,
            "end_y_m": round(float(self.end_xy[1]), 4) if complete else None,
            "has_preceding_cycle": self.has_preceding_cycle,
        }
        if self.reason is not None:
            out["reason"] = self.reason.value
            if self.detail:
                out["detail"] = self.detail
        return out


@dataclass(frozen=True)
class SceneResult:
    """The curation outcome of one scene: coverage, kept or why not."""

    scene: str
    num_frames: int
    num_targets: int
    num_eligible: int
    coverage: SceneCoverage
    kept: bool
    reason: SceneReason | None
    detail: str = ""

    def to_json(self) -> dict[str, Any]:
        return {"scene": self.scene, "frames": self.num_frames, "targets": self.num_targets,
                "eligible_targets": self.num_eligible,
                "event_types": [t.value for t in self.coverage.event_types],
                "onset_windows": list(self.coverage.windows),
                "passes_scene_rule": self.coverage.passes, "kept": self.kept}


@dataclass(frozen=True)
class LTCuration:
    """LT-nuScenes curation of one cache split (build with ``curate``)."""

    cache_key: str
    split: str | tuple[str, ...]
    cfg: LTConfig
    scene_rule: bool
    targets: tuple[TargetResult, ...]  # every sample of the split, cache order
    scenes: tuple[SceneResult, ...]  # every scene of the split, cache order
    frame_tokens: tuple[str, ...]  # all frames of the kept scenes, cache (time) order

    @property
    def scored(self) -> tuple[TargetResult, ...]:
        return tuple(t for t in self.targets if t.reason is None)

    def manifest(self) -> dict[str, Any]:
        """The JSON manifest (schema ``stabledrive-lt-manifest/v1``)."""
        scored = self.scored
        excluded = [t for t in self.targets if t.reason is not None]
        reasons = {r.value: sum(t.reason == r for t in excluded) for r in TargetReason}
        events = {k.value: sum(e.type == k for t in scored for e in t.events) for k in EventType}
        kept = [s.scene for s in self.scenes if s.kept]
        return {
            "schema": MANIFEST_SCHEMA,
            "cache_key": self.cache_key,
            "split": self.split,
            "config": to_dict(self.cfg),
            "scene_rule": "on" if self.scene_rule else "off",
            "kept_scenes": kept,
            "frames": list(self.frame_tokens),
            "targets": [t.to_json() for t in scored],
            "excluded_targets": [t.to_json() for t in excluded],
            "excluded_scenes": [{"scene": s.scene, "reason": s.reason.value, "detail": s.detail}
                                for s in self.scenes if not s.kept and s.reason is not None],
            "scene_coverage": [s.to_json() for s in self.scenes],
            "counts": {
                "samples": len(self.targets),
                "complete_future_targets": sum(t.kinematics is not None for t in self.targets),
                "eligible_targets": sum(t.eligible for t in self.targets),
                "scored_targets": len(scored),
                "scored_targets_with_preceding_cycle": sum(t.has_preceding_cycle
                                                           for t in scored),
                "scenes": len(self.scenes),
                "scenes_passing_scene_rule": sum(s.coverage.passes for s in self.scenes),
                "kept_scenes": len(kept),
                "frames": len(self.frame_tokens),
                "excluded_targets_by_reason": reasons,
                "scored_events_by_type": events,
            },
        }


def heading_change_deg(lidar2global_now: NDArray[np.float64],
                       lidar2global_end: NDArray[np.float64]) -> NDArray[np.float64]:
    """Heading change [deg] from the current lidar pose to a later one, (...,).

    The forward axis (+y, yaw pi/2) of the later lidar frame expressed in the current frame,
    minus pi/2, wrapped to [-180, 180).
    """
    current_from_end = relative_transform(lidar2global_now, lidar2global_end)
    yaw = rotate_yaw(current_from_end, np.full(current_from_end.shape[:-2], np.pi / 2))
    return np.degrees(wrap_angle(yaw - np.pi / 2))


def curate(cache: PlanningCache, split: str | tuple[str, ...], cfg: LTConfig = LTConfig(),
           scene_rule: bool = True) -> LTCuration:
    """Curate LT-nuScenes from one split of a planning cache (GT ego kinematics only).

    Args:
        cache: an opened planning cache.
        split: "mini_train", "mini_val", "all" or any split of the cache manifest.
        cfg: the curation thresholds.
        scene_rule: apply the scene-level rule (False keeps every eligible target).

    Raises:
        ValueError: bad config, a step length other than the cache's, or a split with no
            sample that has a complete future.
    """
    check_lt_config(cfg)
    data_step = cache.data_config.step_s
    if abs(cfg.step_s - data_step) > THRESHOLD_TOLERANCE:
        raise ValueError(f"lt.step_s ({cfg.step_s}) must equal the cache's data.step_s "
                         f"({data_step}): the horizon steps are the cache's keyframes")
    a = cache.arrays
    indices = cache.split_indices(split)
    complete = cache.complete_future(indices)
    if not complete.any():
        raise DataError(f"{cache.root}: split {split!r} has no sample with a complete "
                        f"{cache.data_config.horizon_steps}-step future ({len(indices)} samples), "
                        f"so LT-nuScenes has no target to curate")
    horizon = cache.data_config.horizon_steps
    preliminary: list[TargetResult] = []
    for i, is_complete in zip(indices.tolist(), complete.tolist()):
        common = dict(index=i, sample_token=str(a["sample_token"][i]),
                      scene=str(a["scene_name"][i]), index_in_scene=int(a["index_in_scene"][i]),
                      has_preceding_cycle=bool(a["continuous"][i]))
        if not is_complete:
            preliminary.append(TargetResult(
                kinematics=None, events=(), heading_change_deg=math.nan,
                end_xy=np.full(2, math.nan), reason=TargetReason.INCOMPLETE_FUTURE, **common))
            continue
        end = i + horizon  # a complete future lies in the same scene, contiguous in the cache
        if end >= cache.num_samples or a["scene_name"][end] != a["scene_name"][i]:
            raise DataError(f"{cache.root}: sample {common['sample_token']} has a complete "
                            f"future but no keyframe {horizon} steps ahead in its scene")
        heading = float(heading_change_deg(a["lidar2global"][i], a["lidar2global"][end]))
        end_xy = a["ego_future_xy"][i, -1].astype(np.float64)
        kinematics = target_kinematics(a["ego_future_xy"][i], a["ego_history_xy"][i],
                                       a["ego_history_mask"][i], cfg)
        events = detect_events(kinematics, cfg)
        reason = exclusion_rule(end_xy, heading, cfg)
        detail = ""
        if reason is TargetReason.TURNING:
            detail = f"heading change {heading:+.1f} deg, displacement " \
                     f"{float(np.hypot(*end_xy)):.1f} m"
        elif reason is TargetReason.LANE_CHANGE:
            detail = f"lateral {end_xy[0]:+.2f} m, forward {end_xy[1]:.1f} m"
        elif not events:
            reason = TargetReason.NO_LONGITUDINAL_EVENT
        preliminary.append(TargetResult(kinematics=kinematics, events=events,
                                        heading_change_deg=heading, end_xy=end_xy,
                                        reason=reason, detail=detail, **common))

    by_scene: dict[str, list[TargetResult]] = {}
    for t in preliminary:  # one pass: a scan of every target per scene is quadratic
        by_scene.setdefault(t.scene, []).append(t)
    scenes: list[SceneResult] = []
    for name in cache.scenes_of(indices):
        members = by_scene[name]
        eligible = [t for t in members if t.eligible]
        coverage = scene_coverage([t.events for t in eligible], cfg)
        scene_reason: SceneReason | None
        if not eligible:
            scene_reason, detail = SceneReason.NO_ELIGIBLE_TARGETS, \
                f"{sum(t.kinematics is not None for t in members)} complete-future targets, " \
                f"none eligible"
        elif scene_rule and not coverage.passes:
            scene_reason, detail = SceneReason.SCENE_RULE, coverage.describe()
        else:
            scene_reason, detail = None, ""
        scenes.append(SceneResult(
            scene=name, num_frames=len(members),
            num_targets=sum(t.kinematics is not None for t in members),
            num_eligible=len(eligible), coverage=coverage, kept=scene_reason is None,
            reason=scene_reason,
            detail=detail))

    excluded_scenes = {s.scene: s for s in scenes if not s.kept}
    targets = []
    for t in preliminary:
        if t.reason is None and t.scene in excluded_scenes:
            scene = excluded_scenes[t.scene]
            t = replace(t, reason=TargetReason.SCENE_EXCLUDED,
                        detail=f"scene {t.scene}: {scene.detail}")
        targets.append(t)
    kept = {s.scene for s in scenes if s.kept}
    frames = tuple(t.sample_token for t in targets if t.scene in kept)
    return LTCuration(cache_key=str(cache.manifest["cache_key"]), split=split, cfg=cfg,
                      scene_rule=scene_rule, targets=tuple(targets), scenes=tuple(scenes),
                      frame_tokens=frames)


def write_manifest(manifest: dict[str, Any], path: str | Path) -> Path:
    """Write the manifest as JSON through `stabledrive.outputs.open_output` (atomic)."""
    path = Path(path)
    with open_output(path) as handle:
        json.dump(manifest, handle, indent=1)
        handle.write("\n")
    return path


# ---------------------------------------------------------------------------------------------
# Loading a manifest for evaluation
# ---------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class LTSubset:
    """An LT-nuScenes manifest resolved against the cache it was curated from.

    Attributes:
        path: the manifest file.
        scene_names: kept scenes, cache order.
        frame_indices: (F,) int64 cache rows of all frames of the kept scenes, scene order then
            time order: run sequential inference over these.
        target_indices: (N,) int64 cache rows of the scored targets (a subset of the frames):
            compute metrics over these.
        target_has_preceding_cycle: (N,) bool, the target continues the previous frame of its
            scene, so its preceding planning cycle exists (the TPC population).
        scene_rule: whether the scene rule was applied.
        manifest: the parsed JSON.
    """

    path: Path
    scene_names: tuple[str, ...]
    frame_indices: NDArray[np.int64]
    target_indices: NDArray[np.int64]
    target_has_preceding_cycle: NDArray[np.bool_]
    scene_rule: bool
    manifest: dict[str, Any]


def load_lt_manifest(path: str | Path, cache: PlanningCache) -> LTSubset:
    """Read an LT manifest and check that it belongs to ``cache``.

    Raises:
        FileNotFoundError: no such file.
        ValueError: not an LT manifest, curated from another cache (cache_key differs), no kept
            scene, or frames/targets inconsistent with the cache.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such LT manifest (write one with "
                                f"`stabledrive data lt-curate`)")
    try:
        manifest = json.loads(path.read_text())
    except ValueError as error:  # JSONDecodeError, UnicodeDecodeError: truncated/empty
        raise ValueError(f"{path}: not a readable LT manifest, invalid JSON (truncated or "
                         f"empty? {error})") from None
    if not isinstance(manifest, dict) or manifest.get("schema") != MANIFEST_SCHEMA:
        found = manifest.get("schema") if isinstance(manifest, dict) else type(manifest).__name__
        raise ValueError(f"{path}: not an LT-nuScenes manifest (schema {found!r}, expected "
                         f"{MANIFEST_SCHEMA!r})")
    for key in ("cache_key", "kept_scenes", "frames", "targets", "scene_rule"):
        if key not in manifest:
            raise ValueError(f"{path}: LT manifest lacks the field {key!r}")
    ours = str(cache.manifest["cache_key"])
    if manifest["cache_key"] != ours:
        raise ValueError(f"{path}: curated from the cache with key {manifest['cache_key']}, but "
                         f"cache {cache.root} has key {ours}; re-run `stabledrive data "
                         f"lt-curate --cache {cache.root}`")
    scenes = tuple(manifest["kept_scenes"])
    if not scenes:
        raise ValueError(f"{path}: the manifest keeps no scene (see its excluded_scenes), so "
                         f"there is nothing to evaluate; curate with --scene-rule off to keep "
                         f"every eligible target")
    try:
        frames = cache.indices_of_tokens(manifest["frames"])
        targets = cache.indices_of_tokens([t["sample_token"] for t in manifest["targets"]])
        expected = cache.scene_indices(scenes)
    except DataError as error:
        raise ValueError(f"{path}: {error}") from None
    if not np.array_equal(frames, expected):
        raise ValueError(f"{path}: 'frames' ({len(frames)}) are not all frames of the kept scenes "
                         f"in time order ({len(expected)} in cache {cache.root})")
    if not np.isin(targets, frames).all():
        raise ValueError(f"{path}: some scored targets are not frames of the kept scenes")
    if len(np.unique(targets)) != len(targets):
        raise ValueError(f"{path}: scored targets repeat a sample token")
    if not cache.complete_future(targets).all():
        raise ValueError(f"{path}: some scored targets lack a complete future in cache "
                         f"{cache.root}")
    return LTSubset(path=path, scene_names=scenes, frame_indices=frames,
                    target_indices=np.sort(targets),
                    target_has_preceding_cycle=cache.arrays["continuous"][np.sort(targets)].copy(),
                    scene_rule=manifest["scene_rule"] == "on", manifest=manifest)

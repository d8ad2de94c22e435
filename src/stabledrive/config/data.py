"""Where the data comes from and how its samples become planning records (SPEC §2)."""

from __future__ import annotations

from dataclasses import dataclass

from stabledrive.config.base import check_positive


@dataclass(frozen=True)
class DatasetConfig:
    """Which nuScenes release a run reads.

    Kept apart from `DataConfig`, whose fields are the cache's build settings: the version is
    already part of a cache's key and manifest, and a run trained on a cache reads whatever
    release that cache was built from (so resuming a run never compares it).

    Attributes:
        version: the nuScenes version (``v1.0-mini``, ``v1.0-trainval``) that ``data build``
            and ``reproduce`` read (their ``--version`` overrides it).
    """

    version: str = "v1.0-mini"

    def __post_init__(self) -> None:
        if not isinstance(self.version, str) or not self.version.strip():
            raise ValueError(f"DatasetConfig.version must be a nuScenes version such as "
                             f"'v1.0-mini' or 'v1.0-trainval' (got {self.version!r})")


@dataclass(frozen=True)
class DataConfig:
    """How nuScenes samples become planning records (SPEC §2).

    Attributes:
        horizon_steps: future keyframes T (12 at 0.5 s = 6 s).
        history_steps: past keyframes Hh of ego and agent history (4 at 0.5 s = 2 s).
        step_s: nominal keyframe spacing [s].
        max_continuity_gap_s: a sample continues the previous one iff same scene and
            0 < dt <= this [s].
        command_threshold_m: |x| of the last future position beyond which the command is
            right (x >= t) or left (x <= -t) [m].
        map_chunk_length_m: polylines are cut into chunks of this arc length [m].
        map_points_per_polyline: each chunk is resampled to this many points N.
        map_radius_m: chunks whose nearest point is farther from the ego are dropped [m].
        max_cached_polylines: at most this many nearest chunks are stored per sample.
    """

    horizon_steps: int = 12
    history_steps: int = 4
    step_s: float = 0.5
    max_continuity_gap_s: float = 1.0
    command_threshold_m: float = 2.0
    map_chunk_length_m: float = 20.0
    map_points_per_polyline: int = 10
    map_radius_m: float = 60.0
    max_cached_polylines: int = 64

    def __post_init__(self) -> None:
        check_positive(self, "horizon_steps", "history_steps", "step_s", "max_continuity_gap_s",
                        "map_chunk_length_m", "map_radius_m", "max_cached_polylines")
        if self.map_points_per_polyline < 2:
            raise ValueError("DataConfig.map_points_per_polyline must be >= 2 "
                             f"(got {self.map_points_per_polyline})")
        if self.max_continuity_gap_s < self.step_s:
            raise ValueError(
                f"DataConfig.max_continuity_gap_s ({self.max_continuity_gap_s}) must be >= "
                f"DataConfig.step_s ({self.step_s}), or no two keyframes are ever continuous")


"""The training ground truth of the SparseDrive golden train step: the src builder with the
settings of ``reduced_stage2_train.json``'s ``notes`` (the bundled lanes' lane dividers, not
upstream's divider class, and pieces under 1 m dropped, as the golden GT was built)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from stabledrive.data.sparsedrive_targets import SparseDriveTargets, sparsedrive_targets

TRAIN_MAP_CLASSES = {"ped_crossing": ("ped_crossing",), "lane_divider": ("lane_divider",),
                     "road_boundary": ("road_boundary",)}
EGO_STEPS = 6
AGENT_STEPS = 12
#: ``MapTargetBuilder``'s default length filter, which the golden GT used [m].
MAP_MIN_LENGTH_M = 1.0


def train_targets(cache: Any, dataroot: Path, index: int) -> SparseDriveTargets:
    """Sample ``index``'s ground truth as the golden train step was given it."""
    return sparsedrive_targets(cache, dataroot, index, ego_steps=EGO_STEPS,
                               agent_steps=AGENT_STEPS, map_classes=TRAIN_MAP_CLASSES,
                               map_min_length_m=MAP_MIN_LENGTH_M)

"""The SparseDrive motion-planning head's config: presets, JSON round trip, cross-field checks."""

from __future__ import annotations

from dataclasses import replace

import pytest

from stabledrive.config.base import from_dict, to_dict
from stabledrive.config.sparsedrive_motion import (REDUCED_MOTION, SPARSEDRIVE_6S_MOTION,
                                                   SPARSEDRIVE_STAGE2_MOTION,
                                                   UPSTREAM_OPERATION_ORDER, MotionOperation,
                                                   MotionPlanningConfig)


@pytest.mark.parametrize("config", [SPARSEDRIVE_STAGE2_MOTION, SPARSEDRIVE_6S_MOTION,
                                    REDUCED_MOTION])
def test_presets_survive_the_json_round_trip(config: MotionPlanningConfig) -> None:
    assert from_dict(MotionPlanningConfig, to_dict(config)) == config


def test_presets_say_what_upstream_says() -> None:
    assert (SPARSEDRIVE_STAGE2_MOTION.ego_steps, SPARSEDRIVE_6S_MOTION.ego_steps) == (6, 12)
    # The 6 s configs keep the 3 s plan anchors (kmeans_plan_6.npy, 6 steps).
    assert SPARSEDRIVE_6S_MOTION.plan_anchor_steps == 6
    assert UPSTREAM_OPERATION_ORDER.count(MotionOperation.REFINE) == 1
    assert UPSTREAM_OPERATION_ORDER[-1] is MotionOperation.REFINE
    assert len(UPSTREAM_OPERATION_ORDER) == 22


def test_bad_combinations_are_refused_naming_the_fields() -> None:
    with pytest.raises(ValueError, match="num_heads"):
        replace(REDUCED_MOTION, num_heads=5)
    with pytest.raises(ValueError, match="operation_order"):
        replace(REDUCED_MOTION, operation_order=(MotionOperation.NORM,))
    with pytest.raises(ValueError, match="ego_steps"):
        replace(REDUCED_MOTION, ego_steps=0)

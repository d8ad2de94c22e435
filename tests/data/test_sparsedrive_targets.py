"""SparseDrive training targets: point orderings by hand, the box / future rules on a hand-built
cache, and on the bundled data the golden step's counts, upstream's map classes, ego horizons
and the collate."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch

from stabledrive.config import DataConfig, to_dict
from stabledrive.data.cache import PlanningCache
from stabledrive.data.map_targets import MapTargetBuilder
from stabledrive.data.maps import BUNDLED_CLASSES_LABEL, LanesJsonMapSource
from stabledrive.data.sparsedrive_targets import (NO_MAP_LABEL,
                                                  SparseDriveTargetBuilder, collate_targets,
                                                  point_orderings, sparsedrive_targets)
from stabledrive.nuscenes_names import CATEGORIES

#: The golden train step's sample and GT counts (``reduced_stage2_train.json``).
GOLDEN_INDEX, GOLDEN_BOXES, GOLDEN_MAP = 363, 39, 11
#: A later scene-0916 sample whose ROI holds lane dividers, a road divider and boundaries.
DIVIDERS_INDEX = 403


def assert_close(actual: torch.Tensor, expected: torch.Tensor) -> None:
    """float32 equality within rounding (numpy's, which is faster to import than torch's)."""
    np.testing.assert_allclose(actual.numpy(), expected.numpy(), rtol=1e-6, atol=1e-6)


def test_an_open_line_is_forward_reversed_then_padding() -> None:
    line = np.array([[0.0, 0.0], [1.0, 0.0], [3.0, 1.0]])
    orderings = point_orderings(line, padding=7.0)
    assert orderings.shape == (4, 3, 2)
    np.testing.assert_array_equal(orderings[0], line)
    np.testing.assert_array_equal(orderings[1], [[3.0, 1.0], [1.0, 0.0], [0.0, 0.0]])
    assert (orderings[2:] == 7.0).all()


def test_a_closed_ring_starts_at_every_point_in_both_directions() -> None:
    ring = np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [0.0, 0.0005]])  # closed within 1 mm
    orderings = point_orderings(ring)
    assert orderings.shape == (6, 4, 2)
    a, b, c = ring[:3]
    expected = [[a, b, c, a], [c, a, b, c], [b, c, a, b],
                [c, b, a, c], [a, c, b, a], [b, a, c, b]]
    np.testing.assert_array_equal(orderings, np.asarray(expected))


def hand_built_cache(root: Path) -> PlanningCache:
    """One sample with four agents and an ego future that ends after 3 of 4 steps; no map."""
    car, adult = CATEGORIES.index("vehicle.car"), CATEGORIES.index("human.pedestrian.adult")
    animal = CATEGORIES.index("animal")
    steps = 4
    future = np.zeros((4, steps, 2))
    future[0] = [[1.0, 11.0], [2.0, 13.0], [0.0, 0.0], [0.0, 0.0]]  # known for 2 steps
    future[3] = [[-5.0, 1.0], [-4.0, 1.0], [-3.0, 1.0], [-2.0, 1.0]]
    future_mask = np.zeros((4, steps), bool)
    future_mask[0, :2] = True
    future_mask[3] = True
    arrays: dict[str, Any] = {
        "sample_token": np.array(["s0"]), "scene_name": np.array(["scene-x"]),
        "lidar2global": np.eye(4)[None], "command": np.array([1], np.int8),
        "ego_future_increments": np.array([[[0.0, 1.0], [0.1, 1.5], [0.2, 2.0], [9.0, 9.0]]]),
        "ego_future_mask": np.array([[True, True, True, False]]),
        "agent_counts": np.array([4]), "fut_box_counts": np.zeros(steps, np.int64),
        "map_counts": np.array([0]),
        # a car, a car without lidar points, a pedestrian 60 m away, an animal (no class)
        "agent_category": np.array([car, car, adult, animal]),
        "agent_xy": np.array([[0.0, 10.0], [3.0, 3.0], [0.0, 60.0], [-6.0, 1.0]]),
        "agent_num_lidar_pts": np.array([5, 0, 9, 9]),
        "agent_z": np.array([0.5, 0.5, 1.0, 0.2]),
        "agent_size": np.array([[4.5, 1.9, 1.6], [4.0, 1.8, 1.5], [0.7, 0.7, 1.8],
                                [1.0, 0.5, 0.8]]),
        "agent_yaw": np.array([0.3, 0.0, 0.0, 0.0]),
        "agent_box_velocity": np.array([[1.0, 2.0], [0.0, 0.0], [0.0, 0.0], [0.0, 0.0]]),
        "agent_box_velocity_mask": np.array([True, False, False, False]),
        "agent_future_xy": future, "agent_future_mask": future_mask,
    }
    manifest = {"data_config": to_dict(DataConfig(horizon_steps=steps)),
                "dataroot": str(root), "scene_locations": {}}
    return PlanningCache(root, manifest, arrays)


def test_boxes_futures_and_the_ego_on_a_hand_built_sample(tmp_path: Path) -> None:
    cache = hand_built_cache(tmp_path)
    targets = sparsedrive_targets(cache, tmp_path, 0, ego_steps=4, agent_steps=3)
    assert targets.validate() == {"G": 1, "Ta": 3, "M": 0, "P": 38, "N": 20, "T": 4}
    assert_close(targets.boxes, torch.tensor(
        [[0.0, 10.0, 0.5, 4.5, 1.9, 1.6, 0.3, 1.0, 2.0]]))
    assert targets.labels.tolist() == [0]  # car
    assert_close(targets.agent_increments,
                               torch.tensor([[[1.0, 1.0], [1.0, 2.0], [0.0, 0.0]]]))
    assert targets.agent_mask.tolist() == [[True, True, False]]
    assert_close(targets.ego_increments, torch.tensor(
        [[0.0, 1.0], [0.1, 1.5], [0.2, 2.0], [0.0, 0.0]]))
    assert targets.ego_mask.tolist() == [True, True, True, False]
    assert targets.command.tolist() == [0.0, 1.0, 0.0]  # left
    assert targets.ego_status.tolist() == [0.0] * 10
    assert targets.map_classes_label == NO_MAP_LABEL
    with pytest.raises(ValueError, match="ego_steps=5 must be in 1..4"):
        sparsedrive_targets(cache, tmp_path, 0, ego_steps=5, agent_steps=3)
    with pytest.raises(ValueError, match="index 1 is not a sample of the cache"):
        sparsedrive_targets(cache, tmp_path, 1, ego_steps=4, agent_steps=3)
    with pytest.raises(ValueError, match="name a map kind twice"):
        sparsedrive_targets(cache, tmp_path, 0, ego_steps=4, agent_steps=3,
                            map_classes={"a": ("lane_divider",), "b": ("lane_divider",)})


@pytest.fixture(scope="module")
def builder(mini_cache: Any, dataroot: Path) -> SparseDriveTargetBuilder:
    return SparseDriveTargetBuilder(mini_cache, dataroot, ego_steps=6, agent_steps=12)


def test_the_golden_sample_has_the_golden_counts(mini_cache: Any, dataroot: Path) -> None:
    targets = sparsedrive_targets(
        mini_cache, dataroot, GOLDEN_INDEX, ego_steps=6, agent_steps=12,
        map_classes={"ped_crossing": ("ped_crossing",), "lane_divider": ("lane_divider",),
                     "road_boundary": ("road_boundary",)}, map_min_length_m=1.0)
    sizes = targets.validate()
    assert (sizes["G"], sizes["M"], sizes["Ta"], sizes["T"]) == (GOLDEN_BOXES, GOLDEN_MAP, 12, 6)
    assert float(targets.boxes[:, :2].norm(dim=-1).max()) <= 55.0


def test_upstream_divider_joins_lane_and_road_dividers(builder: SparseDriveTargetBuilder,
                                                       mini_cache: Any, dataroot: Path) -> None:
    targets = builder.sample(DIVIDERS_INDEX)
    kinds = MapTargetBuilder(mini_cache, LanesJsonMapSource(dataroot / "maps"),
                             ("ped_crossing", "lane_divider", "road_divider", "road_boundary"),
                             (30.0, 60.0), 20, min_length_m=1e-6).sample(DIVIDERS_INDEX)
    # ped_crossing 0, divider 1 (both divider kinds), boundary 2, in the builder's order
    assert targets.map_labels.tolist() == [[0, 1, 1, 2][kind] for kind in kinds.labels]
    assert set(kinds.labels.tolist()) >= {1, 2, 3} and 0 not in targets.map_labels.tolist()
    assert_close(targets.map_orderings[:, 0], torch.from_numpy(kinds.points))
    assert targets.map_classes_label == BUNDLED_CLASSES_LABEL


def test_the_ego_future_ends_with_the_scene(mini_cache: Any, dataroot: Path,
                                            builder: SparseDriveTargetBuilder) -> None:
    last = int(mini_cache.scene_rows()[str(mini_cache.arrays["scene_name"][GOLDEN_INDEX])][-1])
    longer = SparseDriveTargetBuilder(mini_cache, dataroot, ego_steps=12, agent_steps=12)
    for index in (last - 8, last - 3, last):
        short, long = builder.sample(index), longer.sample(index)
        assert torch.equal(long.ego_increments[:6], short.ego_increments)
        assert torch.equal(long.ego_mask[:6], short.ego_mask)
        assert int(long.ego_mask.sum()) == min(12, last - index)
        assert not long.ego_increments[~long.ego_mask].any()


def test_collate_stacks_the_ego_and_lists_the_rest(builder: SparseDriveTargetBuilder,
                                                   mini_cache: Any, dataroot: Path) -> None:
    samples = [builder.sample(i) for i in (GOLDEN_INDEX, GOLDEN_INDEX + 1)]
    batch = collate_targets(samples)
    assert batch.ego_increments.shape == (2, 6, 2) and batch.ego_mask.shape == (2, 6)
    assert batch.command.shape == (2, 3) and batch.ego_status.shape == (2, 10)
    assert [len(b) for b in batch.boxes] == [len(s.boxes) for s in samples]
    assert all(torch.equal(a, s.map_orderings) for a, s in zip(batch.map_orderings, samples))
    longer = SparseDriveTargetBuilder(mini_cache, dataroot, ego_steps=12, agent_steps=12)
    with pytest.raises(ValueError, match=r"different step counts \[6, 12\]"):
        collate_targets([samples[0], longer.sample(GOLDEN_INDEX)])

"""K-means anchors of a fresh SparseDrive model fitted on the bundled mini cache's GT.

Every check reads the GT straight from the cache arrays, not through the functions under test.
"""

from __future__ import annotations

from dataclasses import replace
from typing import Any

import numpy as np
import pytest
import torch

from stabledrive.camera_types import DETECTION_CLASSES
from stabledrive.config.sparsedrive import SparseDriveConfig
from stabledrive.models.sparsedrive.anchors import DETECTION_RANGE_M, fit_sparsedrive_anchors
from stabledrive.models.sparsedrive.detection_blocks import BOX_DIMS
from stabledrive.models.sparsedrive.model import SparseDrive

LEFT, STRAIGHT = 1, 2  # command indices (0 is right)


def fitted(cache: Any, indices: np.ndarray, seed: int,
           config: SparseDriveConfig | None = None) -> tuple[SparseDrive, dict[str, str]]:
    torch.manual_seed(0)
    model = SparseDrive(SparseDriveConfig.reduced() if config is None else config)
    return model, fit_sparsedrive_anchors(model, cache, indices, seed)


@pytest.fixture(scope="module")
def train_indices(mini_cache: Any) -> np.ndarray:
    """Every fourth mini_train sample (keeps the map clipping to about a second)."""
    return mini_cache.split_indices("mini_train")[::4]


@pytest.fixture(scope="module")
def one_scene(mini_cache: Any, train_indices: np.ndarray) -> np.ndarray:
    """Every other sample of the first mini_train scene (the map of one scene is read fast)."""
    scene = mini_cache.arrays["scene_name"][train_indices[0]]
    return np.nonzero(mini_cache.arrays["scene_name"] == scene)[0][::2]


@pytest.fixture(scope="module")
def fit(mini_cache: Any, train_indices: np.ndarray) -> tuple[SparseDrive, dict[str, str]]:
    return fitted(mini_cache, train_indices, seed=0)


def anchors_of(model: SparseDrive) -> dict[str, torch.Tensor]:
    head = model.head
    return {"detection": head.det_head.instance_bank.anchor.detach().clone(),
            "map": head.map_head.instance_bank.anchor.detach().clone(),
            "motion": head.motion_plan_head.motion_anchor.detach().clone(),
            "plan": head.motion_plan_head.plan_anchor.detach().clone()}


def agent_rows(cache: Any, indices: np.ndarray) -> np.ndarray:
    offsets = cache.offsets["agent_counts"]
    return np.concatenate([np.arange(offsets[i], offsets[i + 1]) for i in indices])


def test_shapes_are_upstream_formats_and_values_finite(fit: tuple[SparseDrive, dict[str, str]]
                                                       ) -> None:
    model, descriptions = fit
    config = model.config
    anchors = anchors_of(model)
    motion = config.motion
    assert anchors["detection"].shape == (config.det.num_anchor, BOX_DIMS)
    assert anchors["map"].shape == (config.map.num_anchor, config.map.num_sample * 2)
    assert anchors["motion"].shape == (motion.num_agent_classes, motion.agent_modes,
                                       motion.agent_steps, 2)
    assert anchors["plan"].shape == (motion.num_commands, motion.ego_modes,
                                     motion.plan_anchor_steps, 2)
    assert all(bool(torch.isfinite(value).all()) for value in anchors.values())
    assert set(descriptions) == {"detection", "map", "motion", "plan"}
    # upstream's kmeans_det: log sizes 1, sin yaw 1, cos yaw 0, zero velocity for every anchor
    expected_rest = torch.tensor([1.0, 1.0, 1.0, 1.0, 0.0, 0.0, 0.0, 0.0])
    assert torch.equal(anchors["detection"][:, 3:], expected_rest.expand(config.det.num_anchor, 8))
    assert not model.head.motion_plan_head.motion_anchor.requires_grad  # still frozen


def test_detection_centres_lie_where_gt_boxes_are(fit: tuple[SparseDrive, dict[str, str]],
                                                  mini_cache: Any, train_indices: np.ndarray
                                                  ) -> None:
    model, _ = fit
    rows = agent_rows(mini_cache, train_indices)
    a = mini_cache.arrays
    gt = np.column_stack([a["agent_xy"][rows], a["agent_z"][rows]])
    centres = anchors_of(model)["detection"][:, :3].double().numpy()
    nearest = np.sqrt(((centres[:, None] - gt[None]) ** 2).sum(-1)).min(axis=1)
    assert nearest.max() < 5.0  # measured 3.3 m (every third mini_train sample)
    assert np.linalg.norm(centres[:, :2], axis=1).max() < DETECTION_RANGE_M


def test_map_anchors_are_8_m_segments_along_y_inside_the_roi(
        fit: tuple[SparseDrive, dict[str, str]]) -> None:
    model, _ = fit
    num_sample = model.config.map.num_sample
    polylines = anchors_of(model)["map"].reshape(-1, num_sample, 2).double()
    assert torch.allclose(polylines[..., 0], polylines[:, :1, 0].expand(-1, num_sample))
    spacing = polylines[:, 1:, 1] - polylines[:, :-1, 1]
    assert torch.allclose(spacing, torch.full_like(spacing, 8.0 / (num_sample - 1)), atol=1e-5)
    middle = polylines.mean(dim=1)
    assert bool((middle[:, 0].abs() <= 15.0).all() and (middle[:, 1].abs() <= 30.0).all())


def test_plan_anchors_follow_their_command_over_the_first_steps(
        fit: tuple[SparseDrive, dict[str, str]], mini_cache: Any, train_indices: np.ndarray
        ) -> None:
    model, _ = fit
    plan = anchors_of(model)["plan"].double().numpy()  # (C, K, steps, 2), lidar frame
    steps = plan.shape[2]
    end = plan[:, :, -1]  # (C, K, 2)
    assert end[STRAIGHT, :, 1].mean() > 5.0  # forward is +y
    assert np.abs(end[STRAIGHT, :, 0]).max() < 2.0  # |x| < the command threshold
    # left turns go to -x (right turns are too few on the subset: filled from all commands)
    assert (end[LEFT, :, 0] < 0.0).all()
    # k-means means lie inside the data's hull: no anchor goes farther than any GT future at
    # the anchors' last step (taking the last steps of the 12 would)
    complete = train_indices[
        mini_cache.arrays["ego_future_mask"][train_indices, :steps].all(axis=1)]
    reach = mini_cache.arrays["ego_future_xy"][complete, steps - 1, 1].max()
    assert plan[..., 1].max() <= reach + 1e-4


def test_motion_anchors_run_along_each_agents_heading(fit: tuple[SparseDrive, dict[str, str]],
                                                      mini_cache: Any, train_indices: np.ndarray
                                                      ) -> None:
    model, _ = fit
    motion = anchors_of(model)["motion"].double().numpy()  # (classes, Km, Ta, 2)
    end = motion[:, :, -1].reshape(-1, 2)
    moving = np.linalg.norm(end, axis=1) > 1.0
    assert moving.sum() >= 20
    assert (end[moving, 0] > np.abs(end[moving, 1])).mean() >= 0.9  # heading +x
    car = DETECTION_CLASSES.index("car")
    assert (motion[car, :, -1, 0] > -0.5).all()
    # displacements from the current centre: never longer than the GT's longest 6 s one
    rows = agent_rows(mini_cache, train_indices)
    a = mini_cache.arrays
    full = a["agent_future_mask"][rows].all(axis=1)
    longest = np.linalg.norm(a["agent_future_xy"][rows[full], -1] - a["agent_xy"][rows[full]],
                             axis=1).max()
    assert np.linalg.norm(end, axis=1).max() <= longest + 1e-4


def test_the_same_seed_gives_the_same_anchors(mini_cache: Any, one_scene: np.ndarray) -> None:
    model, descriptions = fitted(mini_cache, one_scene, seed=0)
    again, descriptions_again = fitted(mini_cache, one_scene, seed=0)
    first, second = anchors_of(model), anchors_of(again)
    assert all(torch.equal(first[name], second[name]) for name in first)
    assert descriptions == descriptions_again
    other, _ = fitted(mini_cache, one_scene, seed=1)
    assert not torch.equal(anchors_of(other)["detection"], first["detection"])


def test_stage1_gets_perception_anchors_only(mini_cache: Any, one_scene: np.ndarray) -> None:
    reduced = SparseDriveConfig.reduced()
    stage1 = replace(reduced, with_motion_plan=False,
                     map=replace(reduced.map, num_temp_instances=0))
    model, descriptions = fitted(mini_cache, one_scene, seed=0, config=stage1)
    assert set(descriptions) == {"detection", "map"}
    assert float(model.head.det_head.instance_bank.anchor.detach().abs().sum()) > 0.0


def test_too_few_samples_name_the_setting(mini_cache: Any) -> None:
    with pytest.raises(ValueError, match="sparsedrive.det.num_anchor"):
        fitted(mini_cache, np.zeros(0, dtype=np.int64), seed=0)

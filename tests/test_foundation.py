"""Config, geometry, typed containers, batches, the sampler and the ``data`` CLI."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from stabledrive.config import MINI_CPU, StableDriveConfig, with_overrides
from stabledrive.data.sampler import SceneSequentialSampler, scene_segments
from stabledrive.geometry import (box_corners, invert_se3, relative_transform, rotate_yaw,
                                  se3_from_translation_quaternion, transform_points)

angles = st.floats(-np.pi, np.pi, allow_nan=False)
coords = st.floats(-100, 100, allow_nan=False)


def _pose(yaw: float, x: float, y: float) -> np.ndarray:
    return se3_from_translation_quaternion([x, y, 0.0], [np.cos(yaw / 2), 0, 0, np.sin(yaw / 2)])


@settings(max_examples=50, deadline=None)
@given(angles, coords, coords, angles, coords, coords)
def test_relative_transform_round_trip(yaw_a, xa, ya, yaw_b, xb, yb):
    a, b = _pose(yaw_a, xa, ya), _pose(yaw_b, xb, yb)
    a_from_b = relative_transform(a, b)
    points = np.array([[1.0, 2.0], [-3.0, 0.5]])
    back = transform_points(invert_se3(a_from_b), transform_points(a_from_b, points))
    np.testing.assert_allclose(back, points, atol=1e-9)
    np.testing.assert_allclose(a @ np.append(transform_points(a_from_b, points)[0], [0, 1]),
                               b @ np.array([1.0, 2.0, 0, 1]), atol=1e-9)
    heading = rotate_yaw(a_from_b, 0.3)
    np.testing.assert_allclose(np.angle(np.exp(1j * (heading - (yaw_b - yaw_a + 0.3)))), 0,
                               atol=1e-9)


@pytest.mark.parametrize("leading", [(), (3,), (2, 5)])
def test_box_corners_any_leading_shape(leading):
    centre = np.zeros(leading + (2,))
    corners = box_corners(centre, np.full(leading, 4.0), np.full(leading, 2.0),
                          np.full(leading, np.pi / 2))
    assert corners.shape == leading + (4, 2)
    np.testing.assert_allclose(corners.reshape(-1, 4, 2)[0],
                               [[-1, 2], [-1, -2], [1, -2], [1, 2]], atol=1e-12)


def test_config_overrides_are_typed_and_checked():
    cfg = with_overrides(MINI_CPU, ["model.d_model=32", "model.memory=momentum",
                                    "scaffold.d_model=32", "train.steps=7"])
    assert cfg.model.d_model == 32 and cfg.model.memory.value == "momentum"
    assert StableDriveConfig.from_dict(json.loads(cfg.to_json())) == cfg
    with pytest.raises(ValueError, match="'d_modle' is not a field of model"):
        with_overrides(MINI_CPU, ["model.d_modle=3"])
    with pytest.raises(ValueError, match="expected int"):
        with_overrides(MINI_CPU, ["train.steps=abc"])
    with pytest.raises(ValueError, match="scaffold.d_model.*model.d_model"):
        with_overrides(MINI_CPU, ["model.d_model=32"])
    with pytest.raises(ValueError, match="history_frames must be 1, 2 or 4"):
        with_overrides(MINI_CPU, ["model.history_frames=3"])


def test_batches_hold_nearest_agents_and_validate(mini_cache):
    idx = mini_cache.split_indices("mini_val")[:6]
    batch, targets = mini_cache.batch(idx, max_agents=8, max_polylines=4)
    sizes = batch.validate()
    assert sizes["A"] == 8 and sizes["P"] == 4 and targets.validate()["T"] == 12
    off = mini_cache.offsets["agent_counts"]
    for row, i in enumerate(idx):
        all_dist = np.sort(np.linalg.norm(mini_cache.arrays["agent_xy"][off[i]:off[i + 1]],
                                          axis=-1))
        got = torch.linalg.norm(batch.agent_xy[row][batch.agent_mask[row]], dim=-1).numpy()
        np.testing.assert_allclose(np.sort(got), all_dist[:8], rtol=1e-6)
    assert torch.allclose(targets.command.sum(-1), torch.ones(6))
    bad = batch.__class__(**{**batch.__dict__, "agent_xy": batch.agent_xy[:, :3]})
    with pytest.raises(ValueError, match="dim A is 8 but another field has A=3"):
        bad.validate()
    nan = batch.__class__(**{**batch.__dict__,
                             "ego_history_xy": batch.ego_history_xy * float("nan")})
    with pytest.raises(ValueError, match="ego_history_xy: contains NaN"):
        nan.validate()


def test_sampler_plays_contiguous_segments_and_resumes(mini_cache):
    idx = mini_cache.split_indices("mini_train")
    segments = scene_segments(mini_cache.arrays["scene_name"][idx], idx, 3)
    assert len(segments) == 24 and sum(map(len, segments)) == len(idx)
    sampler = SceneSequentialSampler(segments, batch_size=4, seed=1)
    history = [next(sampler) for _ in range(30)]
    for row in range(4):
        played = [int(h[0][row]) for h in history]
        resets = [bool(h[1][row]) for h in history]
        for step in range(1, 30):
            if not resets[step]:
                assert played[step] == played[step - 1] + 1  # contiguous, time order
    state = sampler.state_dict()
    expected = [next(sampler) for _ in range(10)]
    resumed = SceneSequentialSampler(segments, batch_size=4, seed=1)
    resumed.load_state_dict(json.loads(json.dumps(state)))
    for (i1, r1), (i2, r2) in zip(expected, (next(resumed) for _ in range(10))):
        np.testing.assert_array_equal(i1, i2)
        np.testing.assert_array_equal(r1, r2)


def test_sampler_ranks_get_disjoint_segments(mini_cache):
    idx = mini_cache.split_indices("mini_train")
    segments = scene_segments(mini_cache.arrays["scene_name"][idx], idx, 2)
    seen = []
    for rank in range(2):
        sampler = SceneSequentialSampler(segments, batch_size=2, rank=rank, world_size=2)
        seen.append({int(i) for _ in range(60) for i in next(sampler)[0]})
    assert not seen[0] & seen[1]


def test_data_cli_build_and_info(dataroot, tmp_path):
    out = tmp_path / "cache"
    run = subprocess.run([sys.executable, "-m", "stabledrive", "data", "build", "--dataroot",
                          str(dataroot), "--out", str(out)], capture_output=True, text=True)
    assert run.returncode == 0, run.stderr
    assert "404 samples" in run.stdout
    info = subprocess.run([sys.executable, "-m", "stabledrive", "data", "info", "--cache",
                           str(out), "--json"], capture_output=True, text=True)
    summary = json.loads(info.stdout)
    assert summary["splits"]["all"]["complete_future"] == 284
    assert summary["splits"]["mini_val"]["samples"] == 81
    bad = subprocess.run([sys.executable, "-m", "stabledrive", "data", "info", "--cache",
                          str(tmp_path / "missing")], capture_output=True, text=True)
    assert bad.returncode == 2 and "not a planning cache" in bad.stderr
    assert len(bad.stderr.strip().splitlines()) == 1

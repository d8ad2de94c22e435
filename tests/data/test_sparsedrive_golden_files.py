"""The committed SparseDrive golden files (tests/data/sparsedrive, written by
scripts/sparsedrive_golden.py from the real upstream code) are well-formed, and stabledrive's camera
data path still rebuilds the inputs they were computed from.

Equality of our model with these outputs is tested with the model; this file only checks the data.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

GOLDEN = Path(__file__).resolve().parent / "sparsedrive"
DTYPES = {"float32", "int64"}


def read_json(name: str) -> dict:
    return json.loads((GOLDEN / name).read_text())


@pytest.mark.parametrize("stage", [1, 2])
def test_paper_size_shape_files_list_every_tensor(stage: int) -> None:
    payload = read_json(f"stage{stage}_state_shapes.json")
    state = payload["state_dict"]
    assert payload["num_keys"] == len(state) > 1000
    assert payload["config"] == f"projects/configs/sparsedrive_small_stage{stage}.py"
    for key, entry in state.items():
        assert entry["dtype"] in DTYPES, key
        assert all(isinstance(size, int) and size > 0 for size in entry["shape"]), key
    counted = sum(int(np.prod(e["shape"])) for e in state.values() if e["parameter"])
    assert counted == payload["num_parameters"]
    # Anchors are parameters, hence keys an importer must map (shapes from the official config).
    assert state["head.det_head.instance_bank.anchor"]["shape"] == [900, 11]
    assert state["head.map_head.instance_bank.anchor"]["shape"] == [100, 40]


def test_stage1_keys_are_the_stage2_keys_without_the_motion_head() -> None:
    stage1 = read_json("stage1_state_shapes.json")["state_dict"]
    stage2 = read_json("stage2_state_shapes.json")["state_dict"]
    assert set(stage1) < set(stage2)
    assert all(k.startswith("head.motion_plan_head.") for k in set(stage2) - set(stage1))
    assert all(stage1[k]["shape"] == stage2[k]["shape"] for k in stage1)


def test_6s_model_differs_from_stage2_only_in_the_plan_regression_output() -> None:
    """MomAD's 6 s SparseDrive: the keys a 3 s Stage-2 checkpoint cannot fill."""
    six = read_json("stage2_6s_state_shapes.json")
    stage2 = read_json("stage2_state_shapes.json")["state_dict"]
    assert list(six["state_dict"]) == list(stage2)
    last = "head.motion_plan_head.layers.21.plan_reg_branch.4"
    assert six["differs_from_stage2"] == [f"{last}.bias", f"{last}.weight"]
    assert six["state_dict"][f"{last}.weight"]["shape"] == [24, 256]  # 12 steps x (x, y)
    assert stage2[f"{last}.weight"]["shape"] == [12, 256]


def test_reduced_checkpoint_loads_safely_and_has_the_paper_size_keys() -> None:
    checkpoint = torch.load(GOLDEN / "reduced_stage2.pth", map_location="cpu", weights_only=True)
    assert set(checkpoint) == {"state_dict", "meta"}
    state = checkpoint["state_dict"]
    paper = read_json("stage2_state_shapes.json")["state_dict"]
    assert list(state) == list(paper)  # same names, same order; only the sizes are reduced
    for key, tensor in state.items():
        assert isinstance(tensor, torch.Tensor), key
        assert str(tensor.dtype).replace("torch.", "") == paper[key]["dtype"], key
        assert len(tensor.shape) == len(paper[key]["shape"]), key
        assert torch.isfinite(tensor.float()).all(), key
    assert tuple(state["head.det_head.instance_bank.anchor"].shape) == (50, 11)
    assert tuple(state["head.map_head.instance_bank.anchor"].shape) == (20, 40)
    assert checkpoint["meta"]["seed"] == 2024


def test_output_index_matches_the_arrays() -> None:
    index = read_json("reduced_stage2_outputs.json")
    with np.load(GOLDEN / "reduced_stage2_outputs.npz", allow_pickle=False) as arrays:
        assert set(arrays.files) == set(index["arrays"])
        for name, entry in index["arrays"].items():
            array = arrays[name]
            assert list(array.shape) == entry["shape"], name
            assert str(array.dtype) == entry["dtype"], name
            assert entry["frame"] == int(name.split("/")[0].removeprefix("frame")), name
            assert entry["meaning"], name
            if array.dtype.kind == "f":
                assert np.isfinite(array).all(), name
        for frame in range(3):
            for part in ("det/classification/5", "map/prediction/5", "motion/prediction/0",
                         "planning/prediction/0", "result/boxes_3d", "result/final_planning",
                         "state/det_bank/cached_anchor", "input/projection_mat"):
                assert f"frame{frame}/{part}" in arrays.files
        # Frames 1 and 2 read the temporal instances: the det bank was valid when they ran.
        assert arrays["frame1/state/det_bank/mask"].all()
        assert arrays["frame2/state/motion_queue/instance_feature_queue"].shape[1] == 3
    frames = index["frames"]
    assert [f["keyframe"] for f in frames] == [0, 1, 2]
    assert all(f["scene"] == "scene-0916" and len(f["image_sha256"]) == 64 for f in frames)


def test_stabledrive_rebuilds_the_golden_inputs(mini_cache) -> None:
    """The camera inputs the golden run was fed come back from ../shared through
    ``CameraDataset``: metas exactly, images to fp32 rounding of their per-camera statistics."""
    from stabledrive.config import CameraInputConfig
    from stabledrive.data.camera_dataset import CameraDataset

    index = read_json("reduced_stage2_outputs.json")
    dataset = CameraDataset(mini_cache, CameraInputConfig(image_width=176, image_height=64))
    a = mini_cache.arrays
    with np.load(GOLDEN / "reduced_stage2_outputs.npz", allow_pickle=False) as arrays:
        for number, frame in enumerate(index["frames"]):
            row = frame["cache_index"]
            assert str(a["sample_token"][row]) == frame["sample_token"]
            item = dataset[row]
            images = item.cameras.images[0].double()
            np.testing.assert_allclose(images.mean(dim=(-2, -1)).numpy(), frame["image_mean"],
                                       rtol=0, atol=1e-5)
            np.testing.assert_allclose(images.std(dim=(-2, -1)).numpy(), frame["image_std"],
                                       rtol=1e-5)
            np.testing.assert_array_equal(item.cameras.lidar2img.numpy(),
                                          arrays[f"frame{number}/input/projection_mat"])
            np.testing.assert_array_equal(a["lidar2global"][row],
                                          arrays[f"frame{number}/input/img_metas/T_global"])
            assert a["timestamp_us"][row] / 1e6 == arrays[f"frame{number}/input/timestamp"][0]
            command = arrays[f"frame{number}/input/gt_ego_fut_cmd"][0]
            assert command[int(a["command"][row])] == 1.0 and command.sum() == 1.0


def test_train_step_file_has_every_loss_term_and_their_sum() -> None:
    index = read_json("reduced_stage2_train.json")
    with np.load(GOLDEN / "reduced_stage2_train.npz", allow_pickle=False) as arrays:
        assert set(arrays.files) == set(index["arrays"])
        losses = {name.removeprefix("loss/"): float(arrays[name].sum())
                  for name in arrays.files if name.startswith("loss/")}
        grads = [name for name in arrays.files if name.startswith("grad_norm/")]
        expected = {f"det_loss_{part}_{layer}" for part in ("cls", "box", "cns", "yns")
                    for layer in range(6)}
        expected |= {f"map_loss_{part}_{layer}" for part in ("cls", "line") for layer in range(6)}
        expected |= {"motion_loss_cls_0", "motion_loss_reg_0", "planning_loss_cls_0",
                     "planning_loss_reg_0", "planning_loss_status_0", "total"}
        assert set(losses) == expected
        assert all(np.isfinite(value) for value in losses.values())
        terms = sum(value for name, value in losses.items() if name != "total")
        assert losses["total"] == pytest.approx(terms, rel=1e-5)
        paper = read_json("stage2_state_shapes.json")["state_dict"]
        assert len(grads) > 1000
        assert all(name.removeprefix("grad_norm/") in paper for name in grads)
    assert index["frame"]["sample_token"] == read_json("reduced_stage2_outputs.json")[
        "frames"][0]["sample_token"]
    assert index["num_gt"]["boxes"] > 0 and index["num_gt"]["map"] > 0

"""The SparseDrive camera planner: upstream's forward with the memory off, StableDrive's memory
on its plan queries otherwise, played through the planning-cycle protocol on real frames.

The reduced model carries upstream's golden weights (``tests/data/sparsedrive``); the camera
batches come from our camera data path on the three golden scene-0916 frames.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch
from helpers.sparsedrive_golden import IMAGE_HEIGHT, IMAGE_WIDTH, assert_close

from stabledrive.camera_types import CameraBatch
from stabledrive.config import CameraInputConfig, MemoryKind, ModelConfig, Perception
from stabledrive.config.sparsedrive import SparseDriveConfig
from stabledrive.models.protocol import CycleInputs
from stabledrive.models.sparsedrive.model import SparseDrive
from stabledrive.models.sparsedrive.planner import (SparseDriveCyclePlanner, SparseDrivePlanner,
                                                    frame_inputs)


def planner_config(memory: MemoryKind) -> ModelConfig:
    """The planner fields of the reduced model (D = 32, 3 s plans, 6 modes)."""
    return ModelConfig(d_model=32, num_heads=4, horizon_steps=6, memory=memory,
                       perception=Perception.CAMERA)


def golden_planner(golden_model: SparseDrive, memory: MemoryKind) -> SparseDrivePlanner:
    torch.manual_seed(0)
    planner = SparseDrivePlanner(SparseDriveConfig.reduced(), planner_config(memory))
    missing, unexpected = planner.load_state_dict(golden_model.state_dict(), strict=False)
    assert not unexpected
    assert all(name.startswith("memory.") for name in missing), missing
    return planner.eval()


@pytest.fixture(scope="module")
def golden_cameras(golden_frames: list[dict[str, Any]], mini_cache: Any, dataroot: Path
                   ) -> list[CameraBatch]:
    from stabledrive.data.camera_dataset import CameraDataset, collate_camera_items

    dataset = CameraDataset(mini_cache, CameraInputConfig(image_width=IMAGE_WIDTH,
                                                          image_height=IMAGE_HEIGHT),
                            dataroot=dataroot)
    return [collate_camera_items([dataset[int(frame["cache_index"])]])[0]
            for frame in golden_frames]


def recorded_command(reference: dict[str, np.ndarray], index: int) -> torch.Tensor:
    return torch.from_numpy(np.asarray(reference[f"frame{index}/input/gt_ego_fut_cmd"])).float()


def play(planner: SparseDrivePlanner, cameras: list[CameraBatch],
         reference: dict[str, np.ndarray], mini_cache: Any,
         golden_frames: list[dict[str, Any]]) -> list[Any]:
    """The frames through the cycle protocol (one row, state carried); each cycle's output."""
    cycle = SparseDriveCyclePlanner(planner, CameraInputConfig())
    state = cycle.initial_state(1)
    outputs = []
    for index, camera in enumerate(cameras):
        batch, _ = mini_cache.batch([int(golden_frames[index]["cache_index"])], 50, 10,
                                    reset=[index == 0])
        with torch.no_grad():
            output, state = cycle.step(
                CycleInputs(batch, recorded_command(reference, index), camera), state)
        outputs.append(output)
    return outputs


def test_our_camera_batch_gives_upstreams_frame_inputs(
        golden_reference: dict[str, np.ndarray], golden_cameras: list[CameraBatch]) -> None:
    for index, camera in enumerate(golden_cameras):
        frame = frame_inputs(camera)
        tag = f"frame{index}/input"
        assert_close(frame.projection_mat, golden_reference[f"{tag}/projection_mat"],
                     f"{tag}/projection_mat")
        assert_close(frame.image_wh, golden_reference[f"{tag}/image_wh"], f"{tag}/image_wh")
        assert_close(frame.global_from_lidar[0],
                     golden_reference[f"{tag}/img_metas/T_global"], f"{tag}/T_global")
        assert abs(float(frame.timestamp[0]) - float(golden_reference[f"{tag}/timestamp"][0])) \
            < 1e-6


def test_without_memory_the_planner_is_upstreams_sparsedrive(
        golden_reference: dict[str, np.ndarray], golden_model: SparseDrive,
        golden_cameras: list[CameraBatch], mini_cache: Any,
        golden_frames: list[dict[str, Any]]) -> None:
    planner = golden_planner(golden_model, MemoryKind.NONE)
    outputs = play(planner, golden_cameras, golden_reference, mini_cache, golden_frames)
    for index, output in enumerate(outputs):
        tag = f"frame{index}"
        plan = output.plan
        assert_close(plan.increments.reshape(1, 1, 18, 6, 2),
                     golden_reference[f"{tag}/planning/prediction/0"], f"{tag}/plans")
        assert_close(plan.logits.reshape(1, 1, 18),
                     golden_reference[f"{tag}/planning/classification/0"], f"{tag}/logits")
        assert_close(plan.selected[0], golden_reference[f"{tag}/result/final_planning"],
                     f"{tag}/final plan")
        assert bool(plan.history_valid[0]) == (index > 0)
        (row,) = output.perception
        assert_close(row.sparsedrive.detections.boxes[0],
                     golden_reference[f"{tag}/result/boxes_3d"], f"{tag}/boxes")


def test_smm_reads_the_cache_only_with_history_and_a_reset_forgets_it(
        golden_reference: dict[str, np.ndarray], golden_model: SparseDrive,
        golden_cameras: list[CameraBatch], mini_cache: Any,
        golden_frames: list[dict[str, Any]]) -> None:
    base = play(golden_planner(golden_model, MemoryKind.NONE), golden_cameras,
                golden_reference, mini_cache, golden_frames)
    smm_planner = golden_planner(golden_model, MemoryKind.SMM)
    with torch.no_grad():  # a visible memory residual (the trained alpha is not 1e-3)
        alpha = smm_planner.memory.alpha
        assert isinstance(alpha, torch.nn.Parameter)
        alpha.fill_(0.5)
    smm = play(smm_planner, golden_cameras, golden_reference, mini_cache, golden_frames)
    # Frame 0 has no history: q~ = q exactly, so the plans are upstream's bit for bit.
    assert torch.equal(smm[0].plan.increments, base[0].plan.increments)
    assert torch.equal(smm[0].plan.previous_queries, torch.zeros_like(smm[0].plan.queries))
    # Frame 1 reads frame 0's cached q~ (its plans move; the cache is frame 0's queries).
    assert bool(smm[1].plan.history_valid[0])
    assert torch.equal(smm[1].plan.previous_queries, smm[0].plan.queries)
    assert float((smm[1].plan.increments - base[1].plan.increments).abs().max()) > 1e-3
    # A reset at frame 1 equals frame 1 played first.
    cycle = SparseDriveCyclePlanner(smm_planner, CameraInputConfig())
    state = cycle.initial_state(1)
    rows = [int(frame["cache_index"]) for frame in golden_frames]
    with torch.no_grad():
        batch0, _ = mini_cache.batch(rows[:1], 50, 10, reset=[True])
        _, state = cycle.step(CycleInputs(batch0, recorded_command(golden_reference, 0),
                                          golden_cameras[0]), state)
        batch1, _ = mini_cache.batch(rows[1:2], 50, 10, reset=[True])
        reset, _ = cycle.step(CycleInputs(batch1, recorded_command(golden_reference, 1),
                                          golden_cameras[1]), state)
        alone, _ = cycle.step(CycleInputs(batch1, recorded_command(golden_reference, 1),
                                          golden_cameras[1]), cycle.initial_state(1))
    assert not bool(reset.plan.history_valid[0])
    assert torch.equal(reset.plan.increments, alone.plan.increments)
    assert torch.equal(reset.plan.selected, alone.plan.selected)


def test_a_later_frame_never_changes_an_earlier_plan(
        golden_reference: dict[str, np.ndarray], golden_model: SparseDrive,
        golden_cameras: list[CameraBatch], mini_cache: Any,
        golden_frames: list[dict[str, Any]]) -> None:
    planner = golden_planner(golden_model, MemoryKind.SMM)
    clean = play(planner, golden_cameras, golden_reference, mini_cache, golden_frames)
    poisoned_frame = dataclasses.replace(
        golden_cameras[2], images=torch.randn_like(golden_cameras[2].images) * 1e3)
    poisoned = play(planner, golden_cameras[:2] + [poisoned_frame], golden_reference,
                    mini_cache, golden_frames)
    for index in (0, 1):
        assert torch.equal(poisoned[index].plan.selected, clean[index].plan.selected)
    assert not torch.equal(poisoned[2].plan.increments, clean[2].plan.increments)


def test_planner_sizes_must_match_the_motion_head() -> None:
    with pytest.raises(ValueError, match=r"model.d_model \(256\) must equal "
                                         r"sparsedrive.embed_dims \(32\)"):
        SparseDrivePlanner(SparseDriveConfig.reduced(),
                           dataclasses.replace(planner_config(MemoryKind.SMM), d_model=256))
    with pytest.raises(ValueError, match="with_motion_plan"):
        SparseDrivePlanner(SparseDriveConfig.stage1(), ModelConfig())


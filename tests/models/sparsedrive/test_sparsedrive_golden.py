"""Golden equality: the reduced SparseDrive with upstream's weights reproduces upstream's outputs.

Reference data (``tests/data/sparsedrive/reduced_stage2.pth`` + ``reduced_stage2_outputs.npz`` /
``.json``) come from upstream's own model code run by ``scripts/sparsedrive_golden.py`` on
scene-0916 keyframes 0, 1, 2 in sequence (frames 1 and 2 use the carried instances). The image
tensors are rebuilt here by our camera data path from the bundled JPEGs, as that script did
(checked by their sha256). Perception only: the motion-planning head has its own golden test.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch

from stabledrive.config import CameraInputConfig, replace
from stabledrive.config.sparsedrive import SparseDriveConfig
from stabledrive.models.sparsedrive.checkpoint_import import (MOTION_PREFIX, mapped_state_dict,
                                                              read_upstream)
from stabledrive.models.sparsedrive.head import FrameInputs, HeadOutput
from stabledrive.models.sparsedrive.model import SparseDrive, SparseDriveState

DATA = Path(__file__).resolve().parents[2] / "data" / "sparsedrive"
WEIGHTS = DATA / "reduced_stage2.pth"
OUTPUTS = DATA / "reduced_stage2_outputs.npz"
INDEX = DATA / "reduced_stage2_outputs.json"
IMAGE_HEIGHT, IMAGE_WIDTH = 64, 176
# fp32 through a ResNet-50, 6 decoder layers and 3 frames; different op orders (our grid_sample
# batching, attention kernels) give ~1e-6 relative differences; the bound is the 1e-4.
RELATIVE = 1e-4


def require(path: Path) -> None:
    if not path.exists():
        pytest.skip(f"{path} is absent (written by scripts/sparsedrive_golden.py)")


@pytest.fixture(scope="module")
def reference() -> dict[str, np.ndarray]:
    for path in (WEIGHTS, OUTPUTS, INDEX):
        require(path)
    with np.load(OUTPUTS) as arrays:
        return dict(arrays)


@pytest.fixture(scope="module")
def frames_index() -> list[dict[str, Any]]:
    require(INDEX)
    return json.loads(INDEX.read_text())["frames"]


def reduced_perception_model() -> SparseDrive:
    """The reduced model with the golden weights, loaded through the import's key mapping."""
    upstream = read_upstream(WEIGHTS).state_dict
    perception = {name: tensor for name, tensor in upstream.items()
                  if not name.startswith(MOTION_PREFIX)}
    assert len(upstream) - len(perception) > 0  # the motion head's keys, tested elsewhere
    model = SparseDrive(replace(SparseDriveConfig.reduced(), with_motion_plan=False))
    model.load_state_dict(mapped_state_dict(perception, model.state_dict(), str(WEIGHTS)))
    return model.eval()


def frame_images(mini_cache: Any, dataroot: Path, frames: list[dict[str, Any]]
                 ) -> list[torch.Tensor]:
    from stabledrive.data.camera_dataset import CameraDataset

    dataset = CameraDataset(mini_cache, CameraInputConfig(image_width=IMAGE_WIDTH,
                                                          image_height=IMAGE_HEIGHT),
                            dataroot=dataroot)
    images = []
    for frame in frames:
        item = dataset[int(frame["cache_index"])]
        tensor = item.cameras.images.contiguous()
        assert hashlib.sha256(tensor.numpy().tobytes()).hexdigest() == frame["image_sha256"], (
            "our camera pipeline no longer builds the golden input images")
        images.append(tensor)
    return images


def frame_inputs(reference: dict[str, np.ndarray], index: int) -> FrameInputs:
    def array(name: str) -> torch.Tensor:
        return torch.from_numpy(reference[f"frame{index}/input/{name}"])

    return FrameInputs(projection_mat=array("projection_mat"), image_wh=array("image_wh"),
                       timestamp=array("timestamp").double(),
                       global_from_lidar=array("img_metas/T_global")[None].double(),
                       lidar_from_global=array("img_metas/T_global_inv")[None].double())


def assert_close(ours: torch.Tensor, theirs: np.ndarray, name: str) -> None:
    """Equal to ``RELATIVE`` of the reference's magnitude (elementwise, plus that fraction of the
    array's largest value for entries near zero)."""
    expected = torch.from_numpy(np.asarray(theirs)).to(ours.dtype)
    scale = float(expected.abs().max()) if expected.numel() else 0.0
    torch.testing.assert_close(ours.detach(), expected, rtol=RELATIVE, atol=RELATIVE * scale,
                               msg=lambda message: f"{name}: {message}")


def compare_head(output: HeadOutput, reference: dict[str, np.ndarray], prefix: str) -> None:
    for layer, logits in enumerate(output.classification):
        assert_close(logits, reference[f"{prefix}/classification/{layer}"],
                     f"{prefix}/classification/{layer}")
        assert_close(output.prediction[layer], reference[f"{prefix}/prediction/{layer}"],
                     f"{prefix}/prediction/{layer}")
        quality = output.quality[layer]
        if quality is not None:
            assert_close(quality, reference[f"{prefix}/quality/{layer}"],
                         f"{prefix}/quality/{layer}")
    assert_close(output.instance_feature, reference[f"{prefix}/instance_feature"],
                 f"{prefix}/instance_feature")


def test_reduced_model_reproduces_upstream_on_three_frames(
        reference: dict[str, np.ndarray], frames_index: list[dict[str, Any]], mini_cache: Any,
        dataroot: Path) -> None:
    model = reduced_perception_model()
    images = frame_images(mini_cache, dataroot, frames_index)
    state: SparseDriveState | None = None
    for index, frame_images_tensor in enumerate(images):
        tag = f"frame{index}"
        with torch.no_grad():
            # The FPN levels (B, Ncam, D, H, W) by their per-(camera, channel) statistics.
            for level, feature in enumerate(model.extract_feat(frame_images_tensor)):
                flat = feature[0].flatten(start_dim=2)
                assert_close(flat.mean(dim=-1), reference[f"{tag}/fpn_mean/{level}"],
                             f"{tag}/fpn_mean/{level}")
                assert_close(flat.std(dim=-1), reference[f"{tag}/fpn_std/{level}"],
                             f"{tag}/fpn_std/{level}")
            output, state = model(frame_images_tensor, frame_inputs(reference, index), state)
        compare_head(output.det, reference, f"{tag}/det")
        compare_head(output.map, reference, f"{tag}/map")
        assert output.det.instance_id is not None
        assert output.det.instance_id.tolist() == reference[f"{tag}/det/instance_id"].tolist()
        detections, elements = output.detections[0], output.map_elements[0]
        for name in ("boxes_3d", "scores_3d"):
            assert_close(detections[name], reference[f"{tag}/result/{name}"], f"{tag}/{name}")
        assert detections["labels_3d"].tolist() == reference[f"{tag}/result/labels_3d"].tolist()
        assert (detections["instance_ids"].tolist()
                == reference[f"{tag}/result/instance_ids"].tolist())
        assert_close(elements["vectors"], reference[f"{tag}/result/vectors"], f"{tag}/vectors")
        assert_close(elements["scores"], reference[f"{tag}/result/scores"], f"{tag}/scores")
        assert elements["labels"].tolist() == reference[f"{tag}/result/labels"].tolist()
        # The carried instances after the frame (what frames 1 and 2 start from).
        for head, bank in (("det_bank", state.det), ("map_bank", state.map)):
            assert bank is not None
            assert_close(bank.anchor, reference[f"{tag}/state/{head}/cached_anchor"],
                         f"{tag}/{head}/cached_anchor")
            assert_close(bank.confidence, reference[f"{tag}/state/{head}/confidence"],
                         f"{tag}/{head}/confidence")
            assert_close(bank.feature, reference[f"{tag}/state/{head}/cached_feature"],
                         f"{tag}/{head}/cached_feature")
        assert state.det is not None and state.det.instance_id is not None
        assert (state.det.instance_id.tolist()
                == reference[f"{tag}/state/det_bank/instance_id"].tolist())
        # New ids count up from the previous frame's next id. (The stored prev_id arrays all hold
        # the last frame's value: upstream bumps that tensor in place after it was recorded.)
        assert state.det.next_id == int(reference[f"{tag}/det/instance_id"].max()) + 1
        if index > 0:
            assert output.det.temporal_mask is not None
            assert output.det.temporal_mask.tolist() == reference[
                f"{tag}/state/det_bank/mask"].tolist()

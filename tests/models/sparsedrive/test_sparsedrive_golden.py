"""Golden equality: the reduced SparseDrive with upstream's weights reproduces upstream's outputs.

Reference data (``tests/data/sparsedrive/reduced_stage2.pth`` + ``reduced_stage2_outputs.npz`` /
``.json``) come from upstream's own model code run by ``scripts/sparsedrive_golden.py`` on
scene-0916 keyframes 0, 1, 2 in sequence (frames 1 and 2 use the carried instances). The image
tensors are rebuilt here by our camera data path from the bundled JPEGs, as that script did
(checked by their sha256). The weights go through ``stabledrive ckpt import`` (every key
mapped), and the whole model runs: perception, motion forecasts and plans.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch
from helpers.sparsedrive_golden import assert_close, frame_inputs

from stabledrive.models.sparsedrive.head import HeadOutput
from stabledrive.models.sparsedrive.model import SparseDrive, SparseDriveState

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


def compare_motion_and_plans(output: Any, reference: dict[str, np.ndarray], tag: str) -> None:
    motion, agents, planning = output.motion, output.agent_motion, output.planning
    assert motion is not None and agents is not None and planning is not None
    raw = {"motion/classification/0": motion.motion_logits[-1],
           "motion/prediction/0": motion.motion_increments[-1],
           "planning/classification/0": motion.plan_logits[-1],
           "planning/prediction/0": motion.plan_increments[-1],
           "planning/status/0": motion.plan_status[-1]}
    decoded = {"result/trajs_3d": agents.trajectories[0],
               "result/trajs_score": agents.trajectory_scores[0],
               "result/planning_score": planning.scores[0],
               "result/planning": planning.plans[0],
               "result/final_planning": planning.final_plan[0]}
    for name, ours in (raw | decoded).items():
        assert_close(ours, reference[f"{tag}/{name}"], f"{tag}/{name}")
    assert agents.period[0].tolist() == reference[f"{tag}/result/period"].tolist()


def test_reduced_model_reproduces_upstream_on_three_frames(
        golden_reference: dict[str, np.ndarray], golden_model: SparseDrive,
        golden_images: list[torch.Tensor]) -> None:
    reference, model, images = golden_reference, golden_model, golden_images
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
        detections, elements = output.detections, output.map_elements
        assert_close(detections.boxes[0], reference[f"{tag}/result/boxes_3d"], f"{tag}/boxes")
        assert_close(detections.scores[0], reference[f"{tag}/result/scores_3d"], f"{tag}/scores")
        assert detections.labels[0].tolist() == reference[f"{tag}/result/labels_3d"].tolist()
        assert (output.det.instance_id[0, detections.indices[0]].tolist()
                == reference[f"{tag}/result/instance_ids"].tolist())
        assert_close(elements.points[0], reference[f"{tag}/result/vectors"], f"{tag}/vectors")
        assert_close(elements.scores[0], reference[f"{tag}/result/scores"], f"{tag}/scores")
        assert elements.labels[0].tolist() == reference[f"{tag}/result/labels"].tolist()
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
        compare_motion_and_plans(output, reference, tag)
        if index > 0:
            assert output.det.temporal_mask is not None
            assert output.det.temporal_mask.tolist() == reference[
                f"{tag}/state/det_bank/mask"].tolist()

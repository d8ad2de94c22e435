"""The motion-planning head against the real upstream code on 3 consecutive scene-0916 frames.

The golden data (issue #24 item 6b: the reduced SparseDrive model's weights and its recorded head
inputs, outputs and instance-queue states) is fed to our head alone: the recorded detection and
map head outputs in, motion / plan predictions and the decoded plan out. The ego instance's
front-camera feature map (an image derivative, not committed) and the detection anchor encoder
come from our reduced model with the golden weights (its backbone + FPN equal upstream's).
"Equal" is a relative error max|ours - upstream| / max|upstream| <= 1e-4 per tensor (fp32,
CPU); integers are exact.
Frames 1 and 2 use the instance queue.
"""

from __future__ import annotations

import os
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch
from helpers.sparsedrive_golden import MOTION_PREFIX

from stabledrive.checkpoint.partial_load import load_matching
from stabledrive.config.sparsedrive_motion import REDUCED_MOTION, MotionPlanningLossConfig
from stabledrive.models.sparsedrive.instance_queue import InstanceQueue, MotionQueueState
from stabledrive.models.sparsedrive.model import SparseDrive
from stabledrive.models.sparsedrive.motion_decoder import decode_motion
from stabledrive.models.sparsedrive.motion_planning_head import HeadInstances, MotionPlanningHead
from stabledrive.models.sparsedrive.planning_decoder import decode_planning
from stabledrive.training.sparsedrive.motion_losses import motion_losses, planning_losses

FRAMES = (0, 1, 2)
TRAIN_INPUTS_ENV = "STABLEDRIVE_SPARSEDRIVE_MOTION_TRAIN"
LAST_DET_LAYER = 5  # six decoder layers


@pytest.fixture(scope="module")
def golden(golden_state_dict: dict[str, torch.Tensor], golden_reference: dict[str, np.ndarray]
           ) -> tuple[dict[str, torch.Tensor], dict[str, torch.Tensor]]:
    recorded = {name: torch.from_numpy(np.asarray(value))
                for name, value in golden_reference.items()}
    return golden_state_dict, recorded


def _close(ours: torch.Tensor, upstream: torch.Tensor, what: str) -> None:
    assert ours.shape == upstream.shape, f"{what}: shape {tuple(ours.shape)} vs " \
                                         f"{tuple(upstream.shape)}"
    if not upstream.is_floating_point():
        assert torch.equal(ours, upstream), what
        return
    scale = upstream.abs().max().clamp_min(1e-12)
    error = float((ours.double() - upstream.double()).abs().max() / scale)
    assert error <= 1e-4, f"{what}: relative error {error:.2e}"


def _detections(recorded: dict[str, torch.Tensor], frame: int) -> HeadInstances:
    prefix = f"frame{frame}/det/"
    return HeadInstances(
        features=recorded[prefix + "instance_feature"],
        anchor_embed=recorded[prefix + "anchor_embed"],
        logits=recorded[prefix + f"classification/{LAST_DET_LAYER}"],
        anchors=recorded[prefix + f"prediction/{LAST_DET_LAYER}"],
        instance_id=recorded[prefix + "instance_id"],
        quality=recorded[prefix + f"quality/{LAST_DET_LAYER}"])


def _map_instances(recorded: dict[str, torch.Tensor], frame: int) -> HeadInstances:
    prefix = f"frame{frame}/map/"
    return HeadInstances(features=recorded[prefix + "instance_feature"],
                         anchor_embed=recorded[prefix + "anchor_embed"],
                         logits=recorded[prefix + f"classification/{LAST_DET_LAYER}"],
                         anchors=recorded[prefix + f"prediction/{LAST_DET_LAYER}"])


def _pose(recorded: dict[str, torch.Tensor], frame: int) -> torch.Tensor:
    return recorded[f"frame{frame}/input/img_metas/T_global"][None]  # (1, 4, 4) float64


def _continuous(recorded: dict[str, torch.Tensor], frame: int) -> torch.Tensor | None:
    return None if frame == 0 else recorded[f"frame{frame}/state/det_bank/mask"]


def _upstream_state(recorded: dict[str, torch.Tensor], frame: int) -> MotionQueueState:
    """Upstream's queue after ``frame`` (lists stacked oldest first on dim 1) as our state."""
    prefix = f"frame{frame}/state/motion_queue/"

    def queue(name: str) -> torch.Tensor:
        return recorded[prefix + name].permute(0, 2, 1, 3)  # (B, Q, M, F) -> (B, M, Q, F)

    return MotionQueueState(
        agent_features=queue("instance_feature_queue"), agent_anchors=queue("anchor_queue"),
        agent_period=recorded[prefix + "period"], ego_features=queue("ego_feature_queue"),
        ego_anchors=queue("ego_anchor_queue"), ego_period=recorded[prefix + "ego_period"],
        ego_status=recorded[prefix + "prev_ego_status"],
        instance_id=recorded[prefix + "prev_instance_id"],
        confidence=recorded[prefix + "prev_confidence"], global_from_lidar=_pose(recorded, frame))


def test_queue_update_equals_upstream_from_its_previous_state(golden) -> None:
    """One frame of ``InstanceQueue`` from upstream's recorded state and inputs: projection,
    tracking, periods, the ego anchor's speed and the kept confidences (the ego feature, which
    needs the image features, is taken from the record)."""
    _, recorded = golden
    queue = InstanceQueue(REDUCED_MOTION).eval()
    for frame in FRAMES:
        previous = None if frame == 0 else _upstream_state(recorded, frame - 1)
        detections = _detections(recorded, frame)
        readout = queue.read(previous, detections.features, detections.anchors,
                             recorded[f"frame{frame}/det/instance_id"], torch.zeros(1, 32, 2, 6),
                             _pose(recorded, frame), _continuous(recorded, frame))
        upstream = _upstream_state(recorded, frame)
        state = InstanceQueue.close(readout, upstream.ego_features[:, :, -1],
                                    recorded[f"frame{frame}/planning/status/0"],
                                    detections.logits)
        for name in ("agent_features", "agent_anchors", "agent_period", "ego_anchors",
                     "ego_period", "ego_status", "instance_id", "confidence"):
            _close(getattr(state, name), getattr(upstream, name), f"frame {frame} {name}")
    assert int(state.agent_period.max()) == 3 and state.agent_features.shape[2] == 3


def test_decoders_equal_upstream_on_recorded_head_outputs(golden) -> None:
    _, recorded = golden
    for frame in FRAMES:
        result = f"frame{frame}/result/"
        detections = _detections(recorded, frame)
        motion_logits = recorded[f"frame{frame}/motion/classification/0"]
        motion_increments = recorded[f"frame{frame}/motion/prediction/0"]
        decision = decode_planning(recorded[f"frame{frame}/planning/classification/0"],
                                   recorded[f"frame{frame}/planning/prediction/0"],
                                   recorded[f"frame{frame}/input/gt_ego_fut_cmd"],
                                   motion_logits, motion_increments, detections.anchors,
                                   detections.confidence, REDUCED_MOTION.ego_modes,
                                   REDUCED_MOTION.use_rescore)
        _close(decision.scores[0], recorded[result + "planning_score"], f"frame {frame} scores")
        _close(decision.plans[0], recorded[result + "planning"], f"frame {frame} plans")
        _close(decision.final_plan[0], recorded[result + "final_planning"],
               f"frame {frame} final plan")
        if result + "trajs_3d" not in recorded:
            continue
        state = _upstream_state(recorded, frame)
        motion = decode_motion(detections.logits, detections.anchors, detections.quality,
                               motion_logits, motion_increments, state.agent_anchors,
                               state.agent_period, REDUCED_MOTION.motion_decoder_num_output)
        _close(motion.trajectories[0], recorded[result + "trajs_3d"], f"frame {frame} trajs")
        _close(motion.trajectory_scores[0], recorded[result + "trajs_score"],
               f"frame {frame} trajectory scores")
        _close(motion.scores[0], recorded[result + "scores_3d"], f"frame {frame} det scores")
        _close(motion.labels[0], recorded[result + "labels_3d"], f"frame {frame} labels")
        _close(motion.anchor_queue[0], recorded[result + "anchor_queue"],
               f"frame {frame} anchor queue")
        _close(motion.period[0], recorded[result + "period"], f"frame {frame} period")


def test_head_equals_upstream_over_three_frames(golden, golden_model: SparseDrive,
                                                golden_front_maps: list[torch.Tensor]) -> None:
    state_dict, recorded = golden
    head = MotionPlanningHead(REDUCED_MOTION).eval()
    head.load_state_dict({k[len(MOTION_PREFIX):]: v for k, v in state_dict.items()
                          if k.startswith(MOTION_PREFIX)}, strict=True)
    encoder = golden_model.head.det_head.anchor_encoder
    state = None
    for frame in FRAMES:
        detections = _detections(recorded, frame)
        with torch.no_grad():
            output, state = head(detections, _map_instances(recorded, frame),
                                 golden_front_maps[frame],
                                 _pose(recorded, frame), _continuous(recorded, frame), encoder,
                                 state)
        raw = {"motion/classification/0": output.motion_logits[-1],
               "motion/prediction/0": output.motion_increments[-1],
               "planning/classification/0": output.plan_logits[-1],
               "planning/prediction/0": output.plan_increments[-1],
               "planning/status/0": output.plan_status[-1]}
        for name, ours in raw.items():
            _close(ours, recorded[f"frame{frame}/{name}"], f"frame {frame} {name}")
        upstream = _upstream_state(recorded, frame)
        _close(state.ego_features, upstream.ego_features, f"frame {frame} ego feature queue")
        _close(state.ego_anchors, upstream.ego_anchors, f"frame {frame} ego anchor queue")
        decision = decode_planning(output.plan_logits[-1], output.plan_increments[-1],
                                   recorded[f"frame{frame}/input/gt_ego_fut_cmd"],
                                   output.motion_logits[-1], output.motion_increments[-1],
                                   detections.anchors, detections.confidence,
                                   REDUCED_MOTION.ego_modes)
        _close(decision.final_plan[0], recorded[f"frame{frame}/result/final_planning"],
               f"frame {frame} final plan")
        _close(decision.scores[0], recorded[f"frame{frame}/result/planning_score"],
               f"frame {frame} plan scores")
    assert state is not None and int(state.ego_period) == 3


def test_the_3s_upstream_head_loads_into_the_6s_head(golden) -> None:
    state_dict, _ = golden
    head_state = {k[len(MOTION_PREFIX):]: v for k, v in state_dict.items()
                  if k.startswith(MOTION_PREFIX)}
    six = MotionPlanningHead(replace(REDUCED_MOTION, ego_steps=12))
    report = load_matching(six, head_state)
    assert [name for name, _, _ in report.reinitialised] == [
        "layers.21.plan_reg_branch.4.bias", "layers.21.plan_reg_branch.4.weight"]
    assert report.missing == () and report.unexpected == ()
    assert len(report.loaded) == len(head_state) - 2


def test_train_step_outputs_and_losses_equal_upstream(golden, golden_model: SparseDrive) -> None:
    """Frame 0 in training mode (dropout 0, batch-statistics norms): the head's outputs on the
    inputs upstream's training forward gave it, and the five motion / planning loss terms on
    its ground truth and detection assignment. Inputs and ground truth derive from the images
    and annotations, so they are not committed: ``scripts/sparsedrive_motion_inputs.py``
    writes them."""
    state_dict, _ = golden
    path = os.environ.get(TRAIN_INPUTS_ENV)
    if not path or not Path(path).exists():
        pytest.skip(f"needs the training step's recorded head inputs and ground truth (not "
                    f"committed: image and annotation derivatives); set {TRAIN_INPUTS_ENV}")
    with np.load(path) as arrays:
        recorded = {name: torch.from_numpy(arrays[name]) for name in arrays.files}
    head = MotionPlanningHead(replace(REDUCED_MOTION, dropout=0.0)).train()
    head.load_state_dict({k[len(MOTION_PREFIX):]: v for k, v in state_dict.items()
                          if k.startswith(MOTION_PREFIX)}, strict=True)

    def instances(name: str) -> HeadInstances:
        return HeadInstances(recorded[f"{name}/instance_feature"],
                             recorded[f"{name}/anchor_embed"], recorded[f"{name}/classification"],
                             recorded[f"{name}/prediction"], recorded.get(f"{name}/instance_id"))

    output, _ = head(instances("det"), instances("map"), recorded["input/ego_feature_map"],
                     torch.eye(4, dtype=torch.float64)[None], None,
                     golden_model.head.det_head.anchor_encoder, None)
    for name, ours in (("motion/classification", output.motion_logits[-1]),
                       ("motion/prediction", output.motion_increments[-1]),
                       ("planning/classification", output.plan_logits[-1]),
                       ("planning/prediction", output.plan_increments[-1]),
                       ("planning/status", output.plan_status[-1])):
        _close(ours.detach(), recorded[name], f"train {name}")
    cfg = MotionPlanningLossConfig()
    terms = planning_losses(output, recorded["target/gt_ego_fut_trajs"],
                            recorded["target/gt_ego_fut_masks"],
                            recorded["target/gt_ego_fut_cmd"], recorded["target/ego_status"], cfg)
    terms |= motion_losses(output, [(recorded["matches/0/detection"],
                                     recorded["matches/0/truth"])],
                           [recorded["target/gt_agent_fut_trajs"]],
                           [recorded["target/gt_agent_fut_masks"]], cfg)
    assert len(terms) == 5
    for name, value in terms.items():
        upstream = recorded[f"loss/{name}"]  # () or (1,): mmdet keeps num_pos's shape
        _close(value.detach().reshape(upstream.shape), upstream, f"train {name}")

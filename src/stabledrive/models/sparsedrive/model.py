"""SparseDrive-S, the whole camera model: image encoder, depth branch and the task heads.

The module tree mirrors upstream's (``img_backbone``, ``img_neck``, ``depth_branch``,
``head.det_head``, ``head.map_head``, ``head.motion_plan_head``), so an upstream state dict
maps onto ours by identity. Without ``with_motion_plan`` the model is stage 1 (perception).

Known differences from upstream (swc-17/SparseDrive), each deliberate:

- GridMask (``training.sparsedrive.grid_mask``, applied to the images before ``forward``)
  and the denoising groups (0 in the configs) are not here; the targets are
  ``data.sparsedrive_targets``, the detection, map and motion-planning losses
  ``stabledrive.training.sparsedrive`` (``total_loss.sparsedrive_losses``; in train mode
  with dropout 0, one step's 41 loss terms and 1142 gradient norms equal upstream's to <= 3e-7
  and <= 2.1e-6 relative: ``tests/training/sparsedrive/test_perception_losses_golden.py``);
  `DenseDepthNet` computes depths, its loss is not written.
- Carried instances are explicit state (`SparseDriveState`), not module attributes.
- The aggregation is upstream's ``use_deformable_func=False`` path (``grid_sample``); no
  compiled op. Attention is exact fp32 softmax(q k^T / sqrt(d)) v where upstream runs fp16
  flash attention on CUDA (the golden data uses the exact form).
- Fresh models start with zero anchors (upstream reads k-means ``.npy`` files;
  ``anchors.fit_sparsedrive_anchors`` fits the same four from a cache's GT) and PyTorch's
  default initialisation, not upstream's ``init_weights``: weights come from a checkpoint.
- Detection and map decoding are ``perception.sparsedrive_outputs`` (``top_detections``,
  ``top_map_instances``): upstream's boxes, scores, labels and ranking (one class per
  instance: upstream squeezes classes whenever instance ids exist, which the detection head
  always has); ``class_scores`` is aligned with the boxes (upstream leaves its ``cls_scores``
  in pre-sort order), and a kept detection's track id is ``det.instance_id`` at its index.
- The motion-planning head's attention ops use the same explicit softmax attention as the
  perception heads (upstream: mmcv's ``MultiheadAttention``). On the golden frames its outputs
  equal upstream's to <= 6e-7 of their largest value, not to the bit; the difference is not the
  attention (torch's kernel gives the same size) and its source is not yet found.
- ResNet-50 only (pytorch style, plain BatchNorm; no frozen stages, norm_eval or checkpointing)
  and an FPN without extra levels (the configs' num_outs equals the number of inputs).
"""

from __future__ import annotations

import dataclasses

import torch
from torch import nn

from stabledrive.config.sparsedrive import SparseDriveConfig
from stabledrive.models.perception.sparsedrive_outputs import (TopDetections, TopMapInstances,
                                                               top_detections,
                                                               top_map_instances)
from stabledrive.models.sparsedrive.backbone import FPN, DenseDepthNet, ResNet
from stabledrive.models.sparsedrive.detection_blocks import (BOX_DIMS, SparseBox3DEncoder,
                                                             SparseBox3DKeyPointsGenerator,
                                                             SparseBox3DRefinementModule)
from stabledrive.models.sparsedrive.head import (FrameInputs, HeadOutput, Sparse4DHead,
                                                 make_op_builders, operation_order)
from stabledrive.models.sparsedrive.instance_bank import InstanceBank, InstanceBankState
from stabledrive.models.sparsedrive.instance_queue import MotionQueueState
from stabledrive.models.sparsedrive.map_blocks import (SparsePoint3DEncoder,
                                                       SparsePoint3DKeyPointsGenerator,
                                                       SparsePoint3DRefinementModule)
from stabledrive.models.sparsedrive.motion_decoder import MotionDecoding, decode_motion
from stabledrive.models.sparsedrive.motion_planning_head import (HeadInstances,
                                                                 MotionPlanningHead,
                                                                 MotionPlanningOutput,
                                                                 PlanQueryHook)
from stabledrive.models.sparsedrive.planning_decoder import PlanningDecision, decode_planning

# The detection op list drops its first gnn + norm (upstream's ``[2:]``); the map keeps all.
DETECTION_SKIPPED_OPS = 2


def build_detection_head(config: SparseDriveConfig) -> Sparse4DHead:
    """The box head of ``sparsedrive_small_stage{1,2}.py`` at ``config``'s sizes."""
    det, dims = config.det, config.embed_dims
    bank = InstanceBank(
        det.num_anchor, dims, BOX_DIMS, SparseBox3DKeyPointsGenerator(dims),
        det.num_temp_instances, det.confidence_decay, config.max_time_interval,
        config.default_time_interval, feature_grad=False)
    builders = make_op_builders(
        dims, config.num_groups, config.num_levels, config.num_cams,
        dims * 2 if det.decouple_attn else dims, config.dropout, config.attn_drop,
        kps_generator=lambda: SparseBox3DKeyPointsGenerator(dims, det.num_learnable_pts,
                                                            det.fix_scale),
        refine=lambda: SparseBox3DRefinementModule(dims, det.num_classes))
    order = operation_order(config.num_decoder, config.num_single_frame_decoder,
                            DETECTION_SKIPPED_OPS)
    return Sparse4DHead(bank, SparseBox3DEncoder(det.anchor_embed_dims), order, builders, dims,
                        config.num_single_frame_decoder, det.decouple_attn,
                        with_instance_id=True)


def build_map_head(config: SparseDriveConfig) -> Sparse4DHead:
    """The polyline head of ``sparsedrive_small_stage{1,2}.py`` at ``config``'s sizes."""
    cfg, dims = config.map, config.embed_dims
    bank = InstanceBank(
        cfg.num_anchor, dims, cfg.num_sample * 2,
        SparsePoint3DKeyPointsGenerator(dims, cfg.num_sample), cfg.num_temp_instances,
        cfg.confidence_decay, config.max_time_interval, config.default_time_interval,
        feature_grad=True)
    builders = make_op_builders(
        dims, config.num_groups, config.num_levels, config.num_cams,
        dims * 2 if cfg.decouple_attn else dims, config.dropout, config.attn_drop,
        kps_generator=lambda: SparsePoint3DKeyPointsGenerator(
            dims, cfg.num_sample, cfg.num_learnable_pts, cfg.fix_height, cfg.ground_height),
        refine=lambda: SparsePoint3DRefinementModule(dims, cfg.num_sample, cfg.num_classes))
    order = operation_order(config.num_decoder, config.num_single_frame_decoder, 0)
    return Sparse4DHead(bank, SparsePoint3DEncoder(dims, cfg.num_sample), order, builders,
                        dims, config.num_single_frame_decoder, cfg.decouple_attn,
                        with_instance_id=False)


@dataclasses.dataclass(frozen=True)
class SparseDriveState:
    """The instances each head carries to the next frame (None: nothing carried yet);
    ``motion`` is the motion-planning head's instance queue."""

    det: InstanceBankState | None = None
    map: InstanceBankState | None = None
    motion: MotionQueueState | None = None


@dataclasses.dataclass(frozen=True)
class SparseDriveOutput:
    """One frame's outputs: each head's raw outputs and their decoded form.

    Attributes:
        det, map: `HeadOutput` of the two Sparse4D heads.
        detections: upstream's post-processing of the last detection layer
            (``perception.sparsedrive_outputs.top_detections``: boxes (B, K, 10), scores,
            labels, indices; a kept detection's track id is ``det.instance_id`` at its index).
        map_elements: the map head's ranked (instance, class) pairs (``top_map_instances``:
            points (B, M, N, 2) [m], scores, labels, indices).
        motion: the motion-planning head's raw output; agent_motion: its decoded forecasts;
            planning: the decoded plans (needs ``FrameInputs.command``). None without the head.
    """

    det: HeadOutput
    map: HeadOutput
    detections: TopDetections
    map_elements: TopMapInstances
    motion: MotionPlanningOutput | None = None
    agent_motion: MotionDecoding | None = None
    planning: PlanningDecision | None = None


class SparseDriveHead(nn.Module):
    """Container of the task heads (attribute names as upstream's ``SparseDriveHead``)."""

    def __init__(self, det_head: Sparse4DHead, map_head: Sparse4DHead,
                 motion_plan_head: MotionPlanningHead | None = None) -> None:
        super().__init__()
        self.det_head = det_head
        self.map_head = map_head
        if motion_plan_head is not None:
            self.motion_plan_head = motion_plan_head


class SparseDrive(nn.Module):
    """SparseDrive-S over multi-camera images (eval-mode forward; GridMask is training-only
    and not part of this module).

    ``forward(images, frame, state)`` -> (output, new state). Images: (B, Ncam, 3, H, W)
    normalised as upstream (RGB, mean/std of ImageNet in 0..255 units); camera 0 must be the
    front camera (the ego instance reads its stride-32 features).
    """

    def __init__(self, config: SparseDriveConfig) -> None:
        super().__init__()
        self.config = config
        self.img_backbone = ResNet(config.base_channels)
        self.img_neck = FPN(self.img_backbone.out_channels, config.embed_dims)
        self.depth_branch = DenseDepthNet(config.embed_dims, config.num_depth_layers)
        motion_plan_head = (MotionPlanningHead(config.motion) if config.with_motion_plan
                            else None)
        self.head = SparseDriveHead(build_detection_head(config), build_map_head(config),
                                    motion_plan_head)

    def extract_feat(self, images: torch.Tensor) -> list[torch.Tensor]:
        """(B, Ncam, 3, H, W) -> per FPN level (B, Ncam, D, H / s, W / s), s = 4, 8, 16, 32."""
        batch, num_cams = images.shape[:2]
        levels = self.img_neck(self.img_backbone(images.flatten(end_dim=1)))
        return [level.reshape((batch, num_cams) + level.shape[1:]) for level in levels]

    def forward(self, images: torch.Tensor, frame: FrameInputs,
                state: SparseDriveState | None = None, plan_memory: PlanQueryHook | None = None
                ) -> tuple[SparseDriveOutput, SparseDriveState]:
        """Perceive (and, with the motion-planning head, forecast and plan) one frame;
        ``plan_memory`` is the motion head's plan-query hook (`MotionPlanningHead.forward`)."""
        state = SparseDriveState() if state is None else state
        feature_maps = self.extract_feat(images)
        det_output, det_state = self.head.det_head(feature_maps, frame, state.det)
        map_output, map_state = self.head.map_head(feature_maps, frame, state.map)
        last = -1
        quality = det_output.quality[last]
        if quality is None:
            raise ValueError("SparseDrive: the detection head returned no quality estimate")
        detections = top_detections(det_output.classification[last], quality,
                                    det_output.prediction[last], self.config.det.num_output)
        map_elements = top_map_instances(map_output.classification[last],
                                         map_output.prediction[last])
        output = SparseDriveOutput(det=det_output, map=map_output, detections=detections,
                                   map_elements=map_elements)
        if not hasattr(self.head, "motion_plan_head"):
            return output, SparseDriveState(det=det_state, map=map_state)
        motion, agent_motion, planning, motion_state = self.plan(
            feature_maps, frame, det_output, map_output, state.motion, plan_memory)
        output = dataclasses.replace(output, motion=motion, agent_motion=agent_motion,
                                     planning=planning)
        return output, SparseDriveState(det=det_state, map=map_state, motion=motion_state)

    def plan(self, feature_maps: list[torch.Tensor], frame: FrameInputs, det: HeadOutput,
             map_output: HeadOutput, state: MotionQueueState | None,
             plan_memory: PlanQueryHook | None = None
             ) -> tuple[MotionPlanningOutput, MotionDecoding, PlanningDecision | None,
                        MotionQueueState]:
        """The motion-planning head on the last layer of both heads, and its decoders (plans
        only with ``frame.command``)."""
        head: MotionPlanningHead = self.head.motion_plan_head
        last = -1
        detections = HeadInstances(features=det.instance_feature,
                                   anchor_embed=det.anchor_embed,
                                   logits=det.classification[last],
                                   anchors=det.prediction[last], instance_id=det.instance_id,
                                   quality=det.quality[last])
        map_instances = HeadInstances(features=map_output.instance_feature,
                                      anchor_embed=map_output.anchor_embed,
                                      logits=map_output.classification[last],
                                      anchors=map_output.prediction[last])
        front_feature = feature_maps[-1][:, 0]  # (B, D, H / 32, W / 32) of camera 0
        motion, motion_state = head(detections, map_instances, front_feature,
                                    frame.global_from_lidar, det.temporal_mask,
                                    self.head.det_head.anchor_encoder, state, plan_memory)
        motion_cfg = self.config.motion
        agent_motion = decode_motion(
            detections.logits, detections.anchors, detections.quality,
            motion.motion_logits[last], motion.motion_increments[last],
            motion_state.agent_anchors, motion_state.agent_period,
            motion_cfg.motion_decoder_num_output)
        planning = None
        if frame.command is not None:
            planning = decode_planning(
                motion.plan_logits[last], motion.plan_increments[last], frame.command,
                motion.motion_logits[last], motion.motion_increments[last],
                detections.anchors, detections.confidence, motion_cfg.ego_modes,
                motion_cfg.use_rescore)
        return motion, agent_motion, planning, motion_state

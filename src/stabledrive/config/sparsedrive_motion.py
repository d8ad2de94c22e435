"""The SparseDrive motion-planning head's config (``MotionPlanningHead``, ``InstanceQueue``).

Field defaults are the numbers of SparseDrive's ``projects/configs/sparsedrive_small_stage2.py``
(``motion_plan_head``); each docstring names the upstream setting it stands for. Presets:
``SPARSEDRIVE_STAGE2_MOTION`` (the official 3 s checkpoint), ``SPARSEDRIVE_6S_MOTION`` (12 plan
steps, MomAD's 6 s variant of the same head) and ``REDUCED_MOTION`` (the golden-equality model
of ``REDUCED.md``: embed_dims 32).
"""

from __future__ import annotations

import enum
from dataclasses import dataclass, replace

from stabledrive.config.base import check_positive


class MotionOperation(str, enum.Enum):
    """One step of the head's layer sequence (upstream ``operation_order`` strings)."""

    TEMPORAL_ATTENTION = "temp_gnn"  # each instance attends to its own queued past
    AGENT_ATTENTION = "gnn"  # instances and ego attend to the top detections and the ego
    MAP_ATTENTION = "cross_gnn"  # instances and ego attend to the top map instances
    NORM = "norm"
    FFN = "ffn"
    REFINE = "refine"  # motion / plan / status prediction from the current features


#: Upstream's order: three interaction blocks, then one refinement (only it is supervised).
UPSTREAM_OPERATION_ORDER: tuple[MotionOperation, ...] = (
    (MotionOperation.TEMPORAL_ATTENTION, MotionOperation.AGENT_ATTENTION, MotionOperation.NORM,
     MotionOperation.MAP_ATTENTION, MotionOperation.NORM, MotionOperation.FFN,
     MotionOperation.NORM) * 3
    + (MotionOperation.REFINE,)
)


@dataclass(frozen=True)
class MotionPlanningConfig:
    """Sizes and switches of the motion-planning head (upstream names in brackets).

    Attributes:
        embed_dims: D, instance feature width [embed_dims].
        num_heads: attention heads of every attention op [num_groups].
        dropout: attention / FFN dropout, inactive in eval [drop_out].
        decouple_attention: the agent and temporal attentions run on feature ⊕ position (2D
            wide) with ``fc_before`` / ``fc_after`` projections [decouple_attn_motion].
        operation_order: the layer sequence [operation_order].
        ffn_hidden_dims: the FFN's hidden width [ffn.feedforward_channels = embed_dims * 2].
        agent_steps: future steps of each agent's motion, 0.5 s apart [fut_ts].
        agent_modes: motion modes per agent [fut_mode].
        ego_steps: planned steps, 0.5 s apart: 6 = 3 s (official), 12 = 6 s [ego_fut_ts].
        ego_modes: plan modes per command [ego_fut_mode].
        num_commands: driving commands, order [right, left, straight] (upstream hard-codes 3).
        num_agent_classes: detection classes, one motion anchor set each.
        plan_anchor_steps: steps stored in the plan k-means anchors; upstream's 6 s configs
            load the same 6-step ``kmeans_plan_6.npy``, only the end point is read.
        queue_length: frames in the temporal queue, current included [queue_length].
        tracking_threshold: a previous instance continues its queue only above this
            detection confidence [instance_queue.tracking_threshold].
        ego_pool_kernel: (h, w) average-pool kernel of the ego feature encoder, half the stride-32
            map size [int(feature_map_scale / 2)]: (4, 11) for 256 x 704 input.
        num_detections: top detections every instance attends to [num_det].
        num_map_instances: top map instances every instance attends to [num_map].
        sine_embed_dims: width of the sine embedding of an anchor end point that seeds a mode
            query; upstream calls ``gen_sineembed_for_position`` with its default 256.
        status_dims: predicted ego status width (CAN-bus layout, index 6 = forward speed).
        use_rescore: the planning decoder vetoes modes that hit a confident agent's forecast
            [planning_decoder.use_rescore].
        motion_decoder_num_output: instances the motion decoder keeps [SparseBox3DDecoder
            num_output].
    """

    embed_dims: int = 256
    num_heads: int = 8
    dropout: float = 0.1
    decouple_attention: bool = True
    operation_order: tuple[MotionOperation, ...] = UPSTREAM_OPERATION_ORDER
    ffn_hidden_dims: int = 512
    agent_steps: int = 12
    agent_modes: int = 6
    ego_steps: int = 6
    ego_modes: int = 6
    num_commands: int = 3
    num_agent_classes: int = 10
    plan_anchor_steps: int = 6
    queue_length: int = 4
    tracking_threshold: float = 0.2
    ego_pool_kernel: tuple[int, int] = (4, 11)
    num_detections: int = 50
    num_map_instances: int = 10
    sine_embed_dims: int = 256
    status_dims: int = 10
    use_rescore: bool = True
    motion_decoder_num_output: int = 300

    def __post_init__(self) -> None:
        check_positive(self, "embed_dims", "num_heads", "ffn_hidden_dims", "agent_steps",
                       "agent_modes", "ego_steps", "ego_modes", "num_commands",
                       "num_agent_classes", "plan_anchor_steps", "queue_length",
                       "num_detections", "num_map_instances", "sine_embed_dims",
                       "motion_decoder_num_output")
        width = self.embed_dims * (2 if self.decouple_attention else 1)
        if width % self.num_heads:
            raise ValueError(f"MotionPlanningConfig.embed_dims ({self.embed_dims}, x2 with "
                             f"decouple_attention) must divide by num_heads ({self.num_heads})")
        if self.sine_embed_dims % 4:
            raise ValueError(f"MotionPlanningConfig.sine_embed_dims must divide by 4 (sin/cos "
                             f"of x and y), got {self.sine_embed_dims}")
        if MotionOperation.REFINE not in self.operation_order:
            raise ValueError("MotionPlanningConfig.operation_order needs at least one 'refine'")
        if len(self.ego_pool_kernel) != 2 or min(self.ego_pool_kernel) < 1:
            raise ValueError(f"MotionPlanningConfig.ego_pool_kernel must be two ints >= 1, got "
                             f"{self.ego_pool_kernel}")


#: The official SparseDrive-S Stage-2 head (3 s plans).
SPARSEDRIVE_STAGE2_MOTION = MotionPlanningConfig()
#: The same head planning 6 s (MomAD's ``sparsedrive_small_stage2_6s.py``: ego_fut_ts = 12).
SPARSEDRIVE_6S_MOTION = replace(SPARSEDRIVE_STAGE2_MOTION, ego_steps=12)
#: The golden-equality model of ``REDUCED.md`` (32 wide, 4 heads; a 64 x 176 input's stride-32
#: map is 2 x 6, pooled by (1, 3) after the stride-2 conv; the sine embedding follows the width).
REDUCED_MOTION = replace(SPARSEDRIVE_STAGE2_MOTION, embed_dims=32, num_heads=4,
                         ffn_hidden_dims=64, ego_pool_kernel=(1, 3), sine_embed_dims=32,
                         motion_decoder_num_output=30)


@dataclass(frozen=True)
class MotionPlanningLossConfig:
    """Loss weights of the motion-planning head (upstream ``motion_plan_head`` losses).

    Attributes:
        motion_classification: focal loss on the agents' winner mode [motion_loss_cls 0.2].
        motion_regression: L1 on the winner's positions [motion_loss_reg 0.2].
        plan_classification: focal loss on the commanded branch's winner [plan_loss_cls 0.5].
        plan_regression: L1 on the winner's increments [plan_loss_reg 1.0].
        plan_status: L1 on the predicted ego status [plan_loss_status 1.0].
        focal_alpha, focal_gamma: both focal losses' alpha and gamma.
    """

    motion_classification: float = 0.2
    motion_regression: float = 0.2
    plan_classification: float = 0.5
    plan_regression: float = 1.0
    plan_status: float = 1.0
    focal_alpha: float = 0.25
    focal_gamma: float = 2.0

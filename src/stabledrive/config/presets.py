"""The named presets: complete configs, so a command adds nothing to the one it names.

A camera preset sets ``model.perception=camera`` and every preset names its nuScenes release
(``dataset.version``). Comments give where each number comes from (the paper's or ours).
"""

from __future__ import annotations

import dataclasses

from stabledrive.config.data import DatasetConfig
from stabledrive.config.map_head import MapHeadConfig
from stabledrive.config.model import ModelConfig, Perception, PlanPrior, ScaffoldConfig
from stabledrive.config.perception import (BackboneKind, CameraArchitecture, CameraInputConfig,
                                           DetectorConfig,
                                           PerceptionConfig)
from stabledrive.config.protocol import ReproduceConfig
from stabledrive.config.root import StableDriveConfig
from stabledrive.config.sparsedrive import SparseDriveConfig
from stabledrive.config.sparsedrive_train import GridMaskConfig, SparseDriveTrainConfig
from stabledrive.config.train import OptimConfig, TrainConfig


#: Full nuScenes (v1.0-trainval) on GPUs (torchrun). From the paper (implementation details):
#: 11,720 updates per branch (T0, T1; also MomAD† and the no-memory planner here), a total batch
#: of 24 (4 GPUs x 6; per rank = 24 / world size), AdamW lr 1.5e-4, weight decay 1e-3, 500
#: linear warm-up updates, cosine annealing, gradient clipping at L2 norm 25. Ours (the paper
#: gives no number): the base planner's 23,440 updates (the paper starts from a SparseDrive
#: stage-2 checkpoint instead), the SMM initialisation's 5,860, the cosine floor min_lr_ratio
#: 1e-3 (SparseDrive's), 4 segments per scene, the checkpoint cadence.
NUSCENES_FULL = StableDriveConfig(
    dataset=DatasetConfig(version="v1.0-trainval"),
    optim=OptimConfig(lr=1.5e-4, weight_decay=1e-3, warmup_steps=500, grad_clip_norm=25.0),
    train=TrainConfig(steps=11_720, batch_size=0, global_batch_size=24, segments_per_scene=4,
                      checkpoint_every=1000),
    reproduce=ReproduceConfig(base_steps=23_440, smm_init_steps=5_860, branch_steps=11_720,
                              cv_folds=0, train_split="train", eval_split="val",
                              cost_repeats=200),
)

#: A small model for the bundled 10-scene data on a 2-core CPU (all budgets ours): the fast
#: first run. ``reproduce`` trains and evaluates the main fold only (mini_train -> mini_val:
#: every variant, the alpha sweep, LT, cost, the paired intervals), without the 2- and 4-frame
#: history study and without cross-validation; ``mini-cpu-full`` adds both.
#: The velocity prior because, on 8 training scenes, the anchor-residual head overfits (mini_val
#: L2 10.1 m against 7.1 m after a 1000-step base; docs/decisions.md).
MINI_CPU = StableDriveConfig(
    model=ModelConfig(d_model=64, num_heads=4, num_blocks=2, ffn_ratio=2, max_agents=32,
                      plan_prior=PlanPrior.VELOCITY),
    scaffold=ScaffoldConfig(d_model=64),
    optim=OptimConfig(lr=1e-3, warmup_steps=50),
    train=TrainConfig(steps=300, batch_size=8, segments_per_scene=4, log_every=10,
                      checkpoint_every=100, num_threads=1),
    reproduce=ReproduceConfig(base_steps=1000, smm_init_steps=200, branch_steps=600,
                              history_frames=(1,), cv_folds=0, cv_base_steps=600,
                              cv_smm_init_steps=100, cv_branch_steps=300),
)

#: ``mini-cpu`` with the whole protocol: the main fold plus the full-pipeline history study
#: (n = 1, 2, 4), five-fold scene-level cross-validation (each fold with its own history
#: study) and the seed study (the main comparison trained again with seeds 1 and 2: three
#: training seeds with the main run's 0). The cross-validation budgets are smaller than the
#: main fold's (ours) to keep the 5 x 3 SMM pipelines of the folds short on 2 cores.
MINI_CPU_FULL = dataclasses.replace(
    MINI_CPU, reproduce=dataclasses.replace(MINI_CPU.reproduce, history_frames=(1, 2, 4),
                                            cv_folds=5, seeds=(1, 2)),
)

#: The camera planner (``model.perception=camera``) on a CPU with the bundled real images
#: (scene-0916, scene-0061 k0): ResNet-18 at 352 x 128 from random weights (nothing can be
#: downloaded there), so with trainable GroupNorm (``backbone_norm`` auto), a small detector, no
#: augmentation. The backbone trains at the full learning rate: the paper's x 0.1 protects
#: pretrained ImageNet features, which a random initialisation does not have. lr 3e-3 (not the
#: paper's 1.5e-4 at batch 24): a few hundred batch-1 CPU steps must move the box regression by
#: metres; on one real frame 40 steps bring the loss to 0.63 / 0.39 / 0.29 of its start at
#: lr 1e-3 / 3e-3 / 1e-2.
CAMERA_SMOKE = dataclasses.replace(
    MINI_CPU,
    # The anchor prior: the velocity prior reads the ego's previous pose, which the camera
    # planner reads only with the model.ego_history_input ablation.
    model=dataclasses.replace(MINI_CPU.model, perception=Perception.CAMERA,
                              plan_prior=PlanPrior.ANCHOR),
    perception=PerceptionConfig(
        backbone=BackboneKind.RESNET18, backbone_weights="none", backbone_lr_mult=1.0,
        d_model=64,
        detector=DetectorConfig(num_anchors=200, num_temporal_instances=60, num_layers=2,
                                num_heads=4, num_groups=4, num_learned_points=2, ffn_ratio=2,
                                dropout=0.0),
        # 40 polyline queries (12 carried), 2 layers, one keypoint height and one learned
        # offset per point: the default head (100 queries, 6 layers, 300 keypoints each, as
        # SparseDrive's) would dominate a CPU step.
        map=MapHeadConfig(num_instances=40, num_temporal_instances=12, num_layers=2,
                          num_heads=4, num_groups=4, ffn_ratio=2, dropout=0.0,
                          keypoint_heights_m=(0.0,), num_learned_offsets=1),
        images=CameraInputConfig(image_width=352, image_height=128, resize_range=(1.0, 1.0),
                                 rotation_range_deg=(0.0, 0.0), flip=False, photometric=False)),
    optim=OptimConfig(lr=3e-3, warmup_steps=20, grad_clip_norm=10.0),
    train=TrainConfig(steps=250, batch_size=1, segments_per_scene=2, log_every=10,
                      checkpoint_every=50, num_threads=1),
    # ``reproduce --preset camera-smoke`` (the camera planner): the protocol's stages at smoke
    # budgets on the scenes whose every frame has images (scene-0916 here, so train = eval
    # frames): perception 200 steps, base 100, SMM-init 20, every branch 60, the main pipeline
    # only (no history study), no cross-validation, 5 timed cost cycles. All budgets ours.
    reproduce=ReproduceConfig(perception_steps=200, base_steps=100, smm_init_steps=20,
                              branch_steps=60, cv_folds=0, cost_repeats=5),
)

#: The SparseDrive-S camera planner (``perception.architecture=sparsedrive``) on a CPU with the
#: bundled real images: `SparseDriveConfig.smoke` (D = 32, ResNet-50 at width 8, 100 box and 20
#: polyline instances, 6 s plans) at 176 x 64 from random weights, anchors fitted on the split;
#: the planner fields follow the head (D = 32); no GridMask. Budgets as ``camera-smoke``'s. All
#: values ours.
SPARSEDRIVE_SMOKE = dataclasses.replace(
    CAMERA_SMOKE,
    model=dataclasses.replace(CAMERA_SMOKE.model, d_model=32, num_heads=4),
    scaffold=dataclasses.replace(CAMERA_SMOKE.scaffold, d_model=32),
    perception=dataclasses.replace(
        CAMERA_SMOKE.perception, architecture=CameraArchitecture.SPARSEDRIVE,
        images=dataclasses.replace(CAMERA_SMOKE.perception.images, image_width=176,
                                   image_height=64)),
    sparsedrive=SparseDriveConfig.smoke(),
    # No augmentation, as camera-smoke: a few hundred steps from random weights.
    sparsedrive_train=SparseDriveTrainConfig(grid_mask=GridMaskConfig(enabled=False)),
)

#: The perception learning check (``train --stage perception --preset camera-learn``): the
#: camera-smoke front end at 192 x 64 with 900 anchors, single frame (no carried instances),
#: the training-only centre-heatmap head, 150 steps at batch 4 on 2 threads (~3 min on an
#: idle 2-core CPU). Batch 4 because a batch-1 row plays ~20 consecutive, nearly identical
#: frames of one segment before the next: on the 41 scene-0916 frames, 600 samples at batch 4
#: reached mAP 0.27 where 1,000 samples at batch 1 reached 0.065 (README). All values ours.
#: A camera preset (``model.perception=camera``), though the perception stage reads no planner
#: field.
CAMERA_LEARN = dataclasses.replace(
    CAMERA_SMOKE,
    perception=dataclasses.replace(
        CAMERA_SMOKE.perception,
        detector=dataclasses.replace(CAMERA_SMOKE.perception.detector, num_anchors=900,
                                     num_temporal_instances=0),
        loss=dataclasses.replace(CAMERA_SMOKE.perception.loss, heatmap_weight=1.0),
        images=dataclasses.replace(CAMERA_SMOKE.perception.images, image_width=192,
                                   image_height=64)),
    optim=dataclasses.replace(CAMERA_SMOKE.optim, warmup_steps=50),
    train=dataclasses.replace(CAMERA_SMOKE.train, steps=150, batch_size=4, segments_per_scene=4,
                              num_threads=2),
)

#: The paper's camera system (SPEC §9.1): SparseDrive-S as released (ResNet-50, 704 x 256,
#: `SparseDriveConfig.stage2_6s`: the 6 s head of MomAD's variant) with the planning memory on
#: its plan queries, on v1.0-trainval: batch 24 over 4 GPUs (6 per rank), AdamW 1.5e-4, wd 1e-3,
#: 500 warm-up steps, cosine, clip 25. The base stage starts from the official Stage-2
#: checkpoint: ``ckpt import --from sparsedrive sparsedrive_stage2.pth --variant stage2-6s``,
#: then ``reproduce --preset nuscenes-full-camera --init-from`` that file.
NUSCENES_FULL_CAMERA = dataclasses.replace(
    NUSCENES_FULL,
    model=dataclasses.replace(NUSCENES_FULL.model, perception=Perception.CAMERA),
    perception=PerceptionConfig(architecture=CameraArchitecture.SPARSEDRIVE),
    sparsedrive=SparseDriveConfig.stage2_6s(),
    optim=OptimConfig(lr=1.5e-4, weight_decay=1e-3, warmup_steps=500, grad_clip_norm=25.0),
    train=TrainConfig(steps=11_720, batch_size=6, segments_per_scene=4, checkpoint_every=1000),
)

PRESETS: dict[str, StableDriveConfig] = {
    "mini-cpu": MINI_CPU, "mini-cpu-full": MINI_CPU_FULL, "nuscenes-full": NUSCENES_FULL,
    "camera-smoke": CAMERA_SMOKE, "camera-learn": CAMERA_LEARN,
    "sparsedrive-smoke": SPARSEDRIVE_SMOKE,
    "nuscenes-full-camera": NUSCENES_FULL_CAMERA,
}


def get_preset(name: str) -> StableDriveConfig:
    """The named preset; a clear error lists the known names."""
    try:
        return PRESETS[name]
    except KeyError:
        raise ValueError(f"unknown preset {name!r}; known presets: {sorted(PRESETS)}") from None


"""The camera front end (SPEC §9): inference code only, nothing here imports ``training`` or the
planner.

    backbone       CameraBackbone: torchvision ResNet 18/34/50 + 4-level FPN (torchvision.ops)
    aggregation    DeformableAggregation: multi-camera, multi-level grid_sample aggregation at 3D
                   keypoints, and its naive reference loop (tests only)
    instance_bank  the 10-parameter box layout, k-means anchors, InstanceBank
    state          Detections, DetectorOutput, PerceptionState
    temporal       continuity rule, ego-motion compensation, top-K state write
    detector       SparseDetector (decoder layers + temporal propagation), CameraDetector

The containers it reads (CameraBatch, DetectionTargets, the nuScenes detection-10 classes)
live in ``stabledrive.camera_types``, below ``data`` and ``models``.

Submodules are imported explicitly (``from stabledrive.models.perception.detector import ...``).
"""

"""SparseDrive-S in pure PyTorch (swc-17/SparseDrive; issue #24): loads its weights by name.

    model.py             SparseDrive (img_backbone, img_neck, depth_branch, head), its state
                         and output containers, the det / map head builders
    backbone.py          ResNet-50 (any width), FPN, DenseDepthNet
    head.py              Sparse4DHead: the op list, temporal merge, FrameInputs, HeadOutput
    instance_bank.py     learned anchors and the carried instances (explicit state)
    aggregation.py       deformable feature aggregation (grid_sample) + a reference loop
    blocks.py            attention with residual, asymmetric FFN, MLP stacks
    detection_blocks.py  box anchors: encoder, key points, refinement, decoding
    map_blocks.py        polyline anchors: encoder, key points, refinement, decoding
    checkpoint_import.py upstream (mmcv) checkpoint -> a stabledrive checkpoint

The motion-planning head (its own modules): motion_planning_head.py, instance_queue.py,
motion_blocks.py, motion_boxes.py, motion_decoder.py, planning_decoder.py.
"""

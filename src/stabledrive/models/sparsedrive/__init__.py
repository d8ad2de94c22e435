"""SparseDrive-S in pure PyTorch (swc-17/SparseDrive; issue #24): loads its weights by name.

    model.py             SparseDrive (img_backbone, img_neck, depth_branch, head), its state
                         and output containers, the det / map head builders
    backbone.py          ResNet-50 (any width), FPN, DenseDepthNet
    head.py              Sparse4DHead: the op list, temporal merge, FrameInputs, HeadOutput
    instance_bank.py     learned anchors and the carried instances (explicit state)
    aggregation.py       deformable feature aggregation (grid_sample) + a reference loop
    blocks.py            attention with residual, asymmetric FFN, MLP stacks (all heads)
    detection_blocks.py  box anchors: encoder, key points, refinement
    map_blocks.py        polyline anchors: encoder, key points, refinement
    checkpoint_import.py upstream (mmcv) checkpoint -> a stabledrive checkpoint
    anchors.py           k-means anchors of a fresh model from a cache's GT (upstream's
                         tools/kmeans formats)
    motion_planning_head.py  the motion-planning head: op list, mode queries, plan anchors
    instance_queue.py    the agents' and the ego's feature/anchor queue (explicit state)
    motion_blocks.py     the motion-planning refinement module (motion, plan, ego status)
    motion_boxes.py      box layout slots, previous -> current frame transform of anchors
    motion_decoder.py    agents' forecasts as positions
    planning_decoder.py  plans, the command's mode and the collision-aware rescore

Detection and map post-processing (class x centerness top-k, map (instance, class) top-k, box
decoding) is upstream's, in ``stabledrive.models.perception.sparsedrive_outputs``.
"""

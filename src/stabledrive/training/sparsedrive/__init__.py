"""Training-only code of the SparseDrive modules (losses, augmentation); nothing in models/
imports it.

    assignment.py        Hungarian assignment, the focal matching cost, dense per-prediction targets
    detection_losses.py  box targets and the det_loss_{cls,box,cns,yns}_i terms
    map_losses.py        polyline targets (best point ordering) and map_loss_{cls,line}_i
    motion_losses.py     the motion and planning terms (winner-takes-all)
    total_loss.py        every head's terms of one step from the model output and the targets
    grid_mask.py         GridMask, the training images' augmentation
"""

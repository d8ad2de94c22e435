"""Training-only code: nothing in ``stabledrive.models`` imports it (the deployed planner never
needs it).

    losses        base planning loss, GT motion stages, the MSTS objective (pure functions)
    scaffold      MotionStageScaffold: the Motion-Stage Training Scaffold (paper Algorithm 1)
    loop          train(): every protocol stage, exact resume, per-step logs, checkpoints
    distributed   torchrun process group, gradient averaging, rank-0 work

Submodules are imported explicitly (``from stabledrive.training.loop import train``) so that
reading one of them does not load the others.
"""

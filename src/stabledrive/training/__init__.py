"""Training-only code: nothing in ``stabledrive.models`` imports it (the deployed planner never
needs it).

    run           train(): one planner stage, oracle or camera (the one dispatch); stage configs
    engine        one optimiser step (AMP, clip, schedule), its log row, the checkpoint
                  cadence, determinism: what every stage module runs on
    run_state     the run (PlannerRun), checkpoint save / restore, resume checks
    step_log      train_log.csv / train_samples.csv / TensorBoard, the call's meter
    loop          the oracle planner's stages (base, smm-init, smm, msts, momentum)
    camera_loop   the camera planner's stages (images in, perception losses kept)
    perception/   the camera front end alone (detector + map head): loop, losses, matching
    losses        base planning loss, GT motion stages, the MSTS objective (pure functions)
    scaffold      MotionStageScaffold: the Motion-Stage Training Scaffold (paper Algorithm 1)
    precision     autocast / GradScaler for train.amp
    host_memory   freed CPU memory kept for the next step (glibc), no page faults per step
    distributed   torchrun process group, gradient averaging, rank-0 work

Imports go one way: run -> loop / camera_loop / perception.loop -> engine -> run_state, step_log.
Submodules are imported explicitly (``from stabledrive.training.run import train``) so that
reading one of them does not load the others.
"""

"""Everything NAVSIM-specific, in one place that the rest of stabledrive never imports.

* `agent`: the NAVSIM devkit planning agent for a stabledrive checkpoint and its pure frame
  conversions (NAVSIM itself is imported only when ``StableDriveAgent`` is asked for);
* `tracking`: the kinematic ego model and LQR-style tracker used to roll a plan out at 10 Hz;
* `pdm_lite/`: the unofficial local NAVSIM-style score (scene, map, comfort, score, aggregate);
* `evaluate`: ``stabledrive eval --protocol pdm-lite`` over a planning cache, with its reports;
* `mini_log`: a NAVSIM / OpenScene-format log of a bundled nuScenes scene with images
  (``stabledrive navsim build-log``);
* `builders`: model-independent feature / target builders from NAVSIM's ``AgentInput`` /
  ``Scene`` (camera images, ``lidar2img``, trajectory, box and box-motion targets);
* `camera_agent`: the NAVSIM training agent of the SparseDrive camera planner
  (``StableDriveCameraAgent``, NAVSIM imported only when it is asked for);
* `streaming`: the camera agent's training forward with memory carried across a log's frames;
* `stream_order`: sample identities, segments and the stream batch sampler over NAVSIM's
  samples;
* `train`: NAVSIM's training in stream order (``stabledrive navsim train``, ``python -m
  stabledrive.navsim.train``);
* `protocol`: the StableDrive protocol on NAVSIM as a script of NAVSIM runs
  (``stabledrive navsim protocol``) and the export of their Lightning checkpoints.

May import: config, types, geometry, data, metrics, models, training (the camera agent's
losses and optimiser), evaluation (for report writing and the restricted unpickler). Only the
CLI imports this package.
"""

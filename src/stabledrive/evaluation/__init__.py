"""Evaluation of planners under the MomAD protocol: splits, predictions, reports, runs, cost.

* `evaluate`: evaluated samples of a split, prediction files, reference planners, per-sample
  metrics and their summary (calls the pure functions of `stabledrive.metrics`);
* `reports`: ``metrics.json`` / ``metrics.md`` / ``per_sample.csv`` / ``curves.png`` and
  comparisons, written atomically;
* `inference`: a checkpoint (oracle or camera) run sequentially over a cache (state carried
  within scenes);
* `cost`: parameters, counted FLOPs, latency, FPS and peak memory of one planning cycle (per
  part for a camera planner);
* `detection`, `map_ap`, `perception`: the devkit detection bridge, map AP, and the perception
  reports of a camera planner's run; `detector`: a perception checkpoint's detector scored.

May import everything below it (config, types, data, metrics, models, checkpoint, plots,
outputs) and training/ (the MSTS scaffold runs T1-on; `detector` reports the matched training
loss); never navsim/ or reproduce/. training/ never imports evaluation/ (pyproject's
import-linter floors).
"""

from stabledrive.evaluation.evaluate import (
    REFERENCE_PLANNERS,
    PerSample,
    PredictionError,
    compute_per_sample,
    evaluate,
    evaluated_indices,
    load_predictions,
    reference_plans,
    summarize,
)

__all__ = [
    "REFERENCE_PLANNERS",
    "PerSample",
    "PredictionError",
    "compute_per_sample",
    "evaluate",
    "evaluated_indices",
    "load_predictions",
    "reference_plans",
    "summarize",
]

"""Evaluation of planners under the MomAD protocol: splits, predictions, reports, runs, cost.

* `evaluate`: evaluated samples of a split, prediction files, reference planners, per-sample
  metrics and their summary (calls the pure functions of `stabledrive.metrics`);
* `reports`: ``metrics.json`` / ``metrics.md`` / ``per_sample.csv`` / ``curves.png`` and
  comparisons, written atomically;
* `inference`: a checkpoint (oracle or camera) run sequentially over a cache (state carried
  within scenes);
* `cost`: parameters, counted FLOPs, latency, FPS and peak memory of one planning cycle (per
  part for a camera planner).

May import: config, types, data, metrics, models, checkpoint, plots. Never training/ (except the
MSTS scaffold, imported lazily to run T1-on), never navsim/ or reproduce/.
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

"""``stabledrive reproduce``: the StableDrive protocol end to end, with tables and figures.

* `plan`: variant names and labels, folds (cross-validation, the camera run's image scenes),
  fold statistics (pure);
* `run`: `Reproduction`, the stages (train, retire, merge, evaluate, cost), resumable, the
  training on every torchrun rank and the rest on rank 0; the config's ``model.perception``
  adds the camera steps (perception stage, detection / map metrics, per-part cost);
* `report`: tables (Markdown + JSON), figures and ``summary.md`` from finished stages, handed
  over as data (``ReportInputs``, ``FoldEvaluation``).

Imports go one way: run → report → plan. May import everything but navsim/.
"""

from stabledrive.reproduce.plan import (
    CV_VARIANTS,
    LABELS,
    MAIN_VARIANTS,
    REFERENCES,
    Fold,
    cross_validation_folds,
    mean_and_spread,
)
from stabledrive.reproduce.run import Reproduction

__all__ = [
    "CV_VARIANTS",
    "LABELS",
    "MAIN_VARIANTS",
    "REFERENCES",
    "Fold",
    "Reproduction",
    "cross_validation_folds",
    "mean_and_spread",
]

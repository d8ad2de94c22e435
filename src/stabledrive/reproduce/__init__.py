"""``stabledrive reproduce``: the StableDrive protocol end to end, with tables and figures.

* `plan`: variant names and labels, cross-validation folds, fold statistics (pure);
* `run`: `Reproduction`, the stages (train, retire, merge, evaluate, cost), resumable;
* `report`: tables (Markdown + JSON), figures and ``summary.md`` from finished stages.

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

"""What a reproduce run trains and reports: variant names and labels, folds, fold statistics.

Pure data and functions, imported by `run` (the stages) and `report` (the tables and figures).
"""

from __future__ import annotations

import statistics
from dataclasses import dataclass
from typing import Any, Callable

#: Deployable variants: label in tables, and whether the MSTS scaffold runs at inference.
LABELS = {
    "no_memory": "No-memory planner",
    "momad": "MomAD† (momentum, trained)",
    "t0": "SMM planner (T0, SMM-only)",
    "t1_on": "T1-on (MSTS kept)",
    "t1_off": "MSTS-trained planner (T1-off)",
    "stabledrive": "StableDrive (midpoint)",
    "smm_2f": "SMM, 2-frame history",
    "smm_4f": "SMM, 4-frame history",
    "constant-velocity": "constant velocity (reference)",
    "stationary": "stationary (reference)",
}
MAIN_VARIANTS = ("no_memory", "momad", "t0", "t1_on", "t1_off", "stabledrive", "smm_2f",
                 "smm_4f")
CV_VARIANTS = ("no_memory", "momad", "t0", "t1_off", "stabledrive")
REFERENCES = ("constant-velocity", "stationary")
COST_VARIANTS = ("t0", "t1_on", "t1_off", "stabledrive", "no_memory", "momad")


@dataclass(frozen=True)
class Fold:
    """Scenes a fold trains on and evaluates on (a split name or scene names)."""

    name: str
    train: str | tuple[str, ...]
    eval: str | tuple[str, ...]


def cross_validation_folds(scenes: list[str], folds: int) -> list[Fold]:
    """Scene-level folds in cache scene order: fold k holds out every folds-th scene from k."""
    if folds > len(scenes):
        raise ValueError(f"{folds} folds need at least {folds} scenes, the cache has "
                         f"{len(scenes)}")
    out = []
    for k in range(folds):
        held = tuple(scenes[i] for i in range(len(scenes)) if i % folds == k)
        out.append(Fold(f"cv{k}", tuple(s for s in scenes if s not in held), held))
    return out


def mean_and_spread(summaries: list[dict[str, Any]]) -> tuple[dict[str, Any], dict[str, Any]]:
    """Fold mean and sample standard deviation of every reported number (same layout)."""
    def combine(values: list[Any], how: Callable[[list[float]], float]) -> Any:
        first = values[0]
        if isinstance(first, dict):
            return {k: combine([v[k] for v in values], how) for k in first}
        if isinstance(first, list):
            return [combine([v[i] for v in values], how) for i in range(len(first))]
        if isinstance(first, (int, float)) and not isinstance(first, bool):
            return how([float(v) for v in values])
        return first

    def std(values: list[float]) -> float:
        return statistics.stdev(values) if len(values) > 1 else 0.0

    keys = ("reporting", "per_step", "num_samples")
    mean = combine([{k: s[k] for k in keys} for s in summaries], statistics.fmean)
    spread = combine([{k: s[k] for k in keys} for s in summaries], std)
    mean["num_samples"] = int(sum(s["num_samples"] for s in summaries))
    return mean, spread

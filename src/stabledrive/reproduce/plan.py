"""What a reproduce run trains and reports: variant names and labels, folds, fold statistics.

Pure data and functions, imported by `run` (the stages) and `report` (the tables and figures).
"""

from __future__ import annotations

import statistics
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Callable

import numpy as np

if TYPE_CHECKING:
    from stabledrive.data.cache import PlanningCache

#: Deployable variants: label in tables, and whether the MSTS scaffold runs at inference.
LABELS = {
    "no_memory": "No-memory planner",
    "momad": "MomAD† (momentum, trained)",
    "t0": "SMM planner (T0, SMM-only)",
    "t1_on": "T1-on (MSTS kept)",
    "t1_off": "MSTS-trained planner (T1-off)",
    "stabledrive": "StableDrive (midpoint)",
    "smm_2f": "T0 only, 2-frame history",
    "smm_4f": "T0 only, 4-frame history",
    "stabledrive_2f": "StableDrive, 2-frame history (midpoint)",
    "stabledrive_4f": "StableDrive, 4-frame history (midpoint)",
    "constant-velocity": "constant velocity (reference)",
    "stationary": "stationary (reference)",
}
MAIN_VARIANTS = ("no_memory", "momad", "t0", "t1_on", "t1_off", "stabledrive", "smm_2f",
                 "stabledrive_2f", "smm_4f", "stabledrive_4f")
#: The history study's variants (``reproduce.history_frames`` beyond n = 1).
HISTORY_VARIANTS = ("smm_2f", "stabledrive_2f", "smm_4f", "stabledrive_4f")
CV_VARIANTS = ("no_memory", "momad", "t0", "t1_off", "stabledrive", "smm_2f", "stabledrive_2f",
               "smm_4f", "stabledrive_4f")
REFERENCES = ("constant-velocity", "stationary")
COST_VARIANTS = ("t0", "t1_on", "t1_off", "stabledrive", "no_memory", "momad")


def history_suffix(frames: int) -> str:
    """The name suffix of an n-frame pipeline's stages and variants ("" for n = 1)."""
    return "" if frames == 1 else f"_{frames}f"


@dataclass(frozen=True)
class Budgets:
    """Optimiser steps of one fold's stages: base, SMM initialisation, every branch."""

    base: int
    smm_init: int
    branch: int


def smm_init_note(steps: int) -> str:
    """How the tables describe theta_init (0 steps is a labelled shortcut, SPEC §4)."""
    if steps > 0:
        return (f"T0 and T1 of each history length start from a trained SMM initialisation "
                f"theta_init ({steps} steps from the base).")
    return ("SHORTCUT: smm_init_steps = 0, so theta_init is the untrained SMM initialisation "
            "(base weights plus a fresh memory), not a trained SMM checkpoint as in the paper.")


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


def image_scenes(cache: PlanningCache) -> tuple[str, ...]:
    """Scenes (cache order) every sample of which has all six camera images (the fold of a
    camera reproduce run).

    Raises:
        ValueError: there is none (no camera fields, or no complete scene).
    """
    if "camera_present" not in cache.arrays:
        raise ValueError(f"{cache.root}: no camera fields; the camera planner needs images "
                         "(rebuild the cache with `stabledrive data build`)")
    names = np.asarray(cache.arrays["scene_name"]).astype(str)
    complete = np.asarray(cache.arrays["camera_present"]).all(axis=1)
    scenes = tuple(s for s in dict.fromkeys(names.tolist()) if complete[names == s].all())
    if not scenes:
        raise ValueError(f"{cache.root}: no scene has all six camera images in every frame "
                         f"({int(complete.sum())} frames with images); the camera reproduce "
                         "run trains and evaluates on whole scenes")
    return scenes

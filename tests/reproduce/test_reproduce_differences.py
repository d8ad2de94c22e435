"""Paired differences of the reproduce tables equal the table rows' differences (real data)."""

from __future__ import annotations

import numpy as np
import pytest

from stabledrive.config import EvalConfig
from stabledrive.evaluation.evaluate import evaluate, evaluated_indices, reference_plans
from stabledrive.reproduce.differences import (
    METRICS,
    concatenate,
    differences_table,
    paired_differences,
)

STYLE = "paper_per_horizon"


def _evaluate(cache, split, names, lt=False):
    idx = evaluated_indices(cache, cache.split_indices(split))
    scored = None
    if lt:  # every other sample scored, TPC only with a predecessor: masks like the LT subset
        scored = np.arange(len(idx)) % 2 == 0
    out = {}
    for name, planner in names.items():
        plans = reference_plans(cache, idx, planner)
        if name == "t0":  # a third planner: constant velocity, half a metre to the right
            plans = plans + np.array([0.5, 0.0])
        out[name] = evaluate(cache, idx, plans, EvalConfig(), scored=scored,
                             tpc_needs_predecessor=lt)
    return out


@pytest.mark.parametrize("lt", [False, True])
def test_estimates_are_the_table_differences(mini_cache, lt) -> None:
    runs = _evaluate(mini_cache, "all", {"momad": "constant-velocity", "t0": "constant-velocity",
                                         "stationary": "stationary"}, lt)
    per = {name: p for name, (p, _) in runs.items()}
    rows = paired_differences(per, ("stationary", "momad", "t0"), num_resamples=200, seed=0)
    assert [(r["variant"], r["reference"]) for r in rows] == [
        ("stationary", "momad"), ("t0", "momad"), ("stationary", "t0"), ("momad", "t0")]
    for row in rows:
        assert row["num_scenes"] == 10
        for metric, _, scale in METRICS:
            table = (runs[row["variant"]][1]["reporting"][STYLE][metric]["avg"]
                     - runs[row["reference"]][1]["reporting"][STYLE][metric]["avg"]) * scale
            d = row[metric]
            assert d["estimate"] == pytest.approx(table, abs=1e-9), (row["variant"], metric)
            assert d["low"] <= d["estimate"] + 1e-9 and d["estimate"] <= d["high"] + 1e-9
    # Stationary against constant velocity: far worse L2 in every scene, so the interval
    # excludes zero; its MomAD TPC is zero, so that difference is negative everywhere.
    stationary = rows[0]
    assert stationary["l2_m"]["low"] > 5.0 and stationary["l2_m"]["excludes_zero"]
    assert stationary["tpc_momad_m"]["high"] < 0
    text = differences_table(rows, {"momad": "MomAD†", "t0": "T0"}, 200, 0)
    assert "| stationary | MomAD† |" in text and " *" in text


def test_pooled_folds_are_the_concatenated_samples(mini_cache) -> None:
    scenes = list(mini_cache.manifest["scenes"])
    parts = []
    for fold in (scenes[:5], scenes[5:]):
        idx = evaluated_indices(mini_cache, mini_cache.scene_indices(fold))
        parts.append(evaluate(mini_cache, idx, reference_plans(mini_cache, idx, "stationary"),
                              EvalConfig())[0])
    pooled = concatenate(parts)
    assert len(pooled.sample_tokens) == 284 and len(set(pooled.scene_names)) == 10
    np.testing.assert_array_equal(pooled.l2_m, np.concatenate([p.l2_m for p in parts]))

"""Paired scene-bootstrap differences for the comparison tables of ``stabledrive reproduce``.

For every variant of a table and each reference (MomAD† and T0), the difference variant -
reference of the paper-style "avg" of L2, collision rate and both TPCs, with a 95 % interval
from :func:`stabledrive.metrics.bootstrap.paired_scene_bootstrap` (scenes resampled, seeded).
The values and masks are the ones ``stabledrive.evaluation.summarize`` averages, so each
estimate equals the difference of the two table rows.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from typing import Any

import numpy as np
from numpy.typing import NDArray

from stabledrive.evaluation.evaluate import PerSample
from stabledrive.metrics.aggregate import STEPS_PER_SECOND
from stabledrive.metrics.bootstrap import paired_scene_bootstrap

#: (metric, column title, factor to the table's unit).
METRICS = (("l2_m", "ΔL2 avg (m)", 1.0), ("collision_rate", "ΔCol avg (%)", 100.0),
           ("tpc_momad_m", "ΔTPC avg (m)", 1.0),
           ("tpc_aligned_m", "ΔTPC-aligned avg (m)", 1.0))
#: The ``PerSample`` field behind each metric.
FIELDS = {"l2_m": "l2_m", "collision_rate": "collision", "tpc_momad_m": "tpc_momad_m"}
#: The references every variant is compared with, in table order.
REFERENCES = ("momad", "t0")


def reported_values(per: PerSample, metric: str) -> tuple[NDArray[np.float64], NDArray[np.bool_]]:
    """Per-sample values (N, J) at the paper-style horizons (whole seconds) and their mask.

    L2 and collision count on the scored rows, the MomAD TPC on the TPC-scored rows, the
    aligned TPC where it has a value on a TPC-scored row; the aligned TPC (T-1 steps) is cut to
    whole seconds, as in the summary. Collision is in percent.
    """
    if metric == "tpc_aligned_m":
        steps = 2 * (per.tpc_aligned_m.shape[1] // 2)
        columns = np.arange(STEPS_PER_SECOND - 1, steps, STEPS_PER_SECOND)
        mask = per.tpc_aligned_mask[:, columns] & per.tpc_scored[:, None]
        return per.tpc_aligned_m[:, columns].astype(np.float64), mask
    values = np.asarray(getattr(per, FIELDS[metric]))
    columns = np.arange(STEPS_PER_SECOND - 1, values.shape[1], STEPS_PER_SECOND)
    rows = per.tpc_scored if metric == "tpc_momad_m" else per.scored
    scale = {m: f for m, _, f in METRICS}[metric]
    mask = np.broadcast_to(rows[:, None], (len(rows), len(columns))).copy()
    return values[:, columns].astype(np.float64) * scale, mask


def concatenate(parts: Sequence[PerSample]) -> PerSample:
    """The samples of several evaluations (e.g. the held-out folds) as one ``PerSample``."""
    return PerSample(**{f.name: np.concatenate([getattr(p, f.name) for p in parts])
                        for f in dataclasses.fields(PerSample)})


def paired_differences(per_sample: dict[str, PerSample], names: Sequence[str], *,
                       references: Sequence[str] = REFERENCES, num_resamples: int,
                       seed: int) -> list[dict[str, Any]]:
    """Every (variant, reference) pair of ``names`` with bootstrap intervals per metric.

    Returns:
        Rows {"variant", "reference", "num_scenes", metric: {"estimate", "low", "high",
        "excludes_zero"}} in table order (references first by ``references``).

    Raises:
        ValueError: two evaluations of a pair do not cover the same samples in the same order.
    """
    rows = []
    for reference in references:
        if reference not in per_sample:
            continue
        base = per_sample[reference]
        for name in names:
            if name == reference or name not in per_sample:
                continue
            per = per_sample[name]
            if not np.array_equal(per.sample_tokens, base.sample_tokens):
                raise ValueError(f"paired differences: {name!r} and {reference!r} were "
                                 "evaluated on different samples")
            row: dict[str, Any] = {"variant": name, "reference": reference}
            for metric, _, _ in METRICS:
                values, mask = reported_values(per, metric)
                reference_values, _ = reported_values(base, metric)
                result = paired_scene_bootstrap(values, reference_values, mask,
                                                per.scene_names, num_resamples=num_resamples,
                                                seed=seed)
                row["num_scenes"] = result.num_scenes
                row[metric] = {"estimate": result.estimate, "low": result.low,
                               "high": result.high, "excludes_zero": result.excludes_zero}
            rows.append(row)
    return rows


def differences_table(rows: Sequence[dict[str, Any]], labels: dict[str, str],
                      num_resamples: int, seed: int) -> str:
    """A Markdown section: estimate [95 % interval] per metric, * where it excludes zero."""
    if not rows:
        return ""
    header = "| variant | minus | " + " | ".join(title for _, title, _ in METRICS) + " |"
    note = (f"95 % percentile intervals from {num_resamples} paired bootstrap resamples of the "
            f"{rows[0]['num_scenes']} evaluation scenes (seed {seed}); * = the interval "
            "excludes 0. Negative = lower than the reference (better for every column).")
    if rows[0]["num_scenes"] < 2:
        note += (" With one evaluation scene every resample is that scene: the intervals have "
                 "no width and say nothing, so none is marked.")
    lines = ["## Paired differences (StableDrive paper style avg, variant − reference)", "",
             note, "", header, "|" + "---|" * (len(METRICS) + 2)]
    for row in rows:
        cells = []
        for metric, _, _ in METRICS:
            d = row[metric]
            mark = " *" if d["excludes_zero"] else ""
            cells.append(f"{d['estimate']:+.3f} [{d['low']:+.3f}, {d['high']:+.3f}]{mark}")
        lines.append(f"| {labels.get(row['variant'], row['variant'])} | "
                     f"{labels.get(row['reference'], row['reference'])} | "
                     + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"

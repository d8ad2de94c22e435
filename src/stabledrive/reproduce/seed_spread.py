"""The seed-spread table of ``stabledrive reproduce`` (``reproduce.seeds``).

The main comparison's variants are trained again from scratch with other training seeds
(``train.seed``), on the same splits at the same budgets; this module summarises the spread of
their paper-style averages over all seeds (the main run's first), beside the main run's
scene-bootstrap intervals. A difference against MomAD† or T0 **counts** only where both exclude
0: the bootstrap interval of the main seed (sampling of scenes) and the range of the
difference over the seeds (the seed's own effect).
"""

from __future__ import annotations

import json
import statistics
from pathlib import Path
from typing import Any

from stabledrive.outputs import write_text
from stabledrive.reproduce.differences import REFERENCES

__all__ = ["SEED_METRICS", "SEED_VARIANTS", "seed_spread", "seed_spread_markdown",
           "write_seed_spread"]

#: Variants trained per seed: the main comparison's and the train-retire panel's.
SEED_VARIANTS = ("no_memory", "momad", "t0", "t1_on", "t1_off", "stabledrive")
#: (summary key, column title, factor to the table's unit): paper-style "avg" values.
SEED_METRICS = (("l2_m", "L2 avg (m)", 1.0), ("collision_rate", "Col. avg (%)", 100.0),
                ("tpc_momad_m", "TPC avg (m)", 1.0))


def _average(summary: dict[str, Any], metric: str, factor: float) -> float:
    return float(summary["reporting"]["paper_per_horizon"][metric]["avg"]) * factor


def _spread(values: list[float]) -> dict[str, float]:
    return {"mean": statistics.fmean(values),
            "std": statistics.stdev(values) if len(values) > 1 else 0.0,
            "min": min(values), "max": max(values)}


def seed_spread(summaries: dict[int, dict[str, dict[str, Any]]],
                bootstrap: list[dict[str, Any]]) -> dict[str, Any]:
    """Spread over seeds of every variant's averages and of its differences to the references.

    Args:
        summaries: seed -> variant -> its ``metrics.json`` summary (every seed the same
            variants; the first seed is the main run's).
        bootstrap: the main run's paired differences (``paired_differences`` rows: variant,
            reference, and per metric estimate / low / high / excludes_zero).

    Returns:
        {"seeds": [...], "variants": {variant: {metric: spread}}, "differences":
        [{"variant", "reference", metric: {spread..., "seeds_exclude_zero",
        "bootstrap_excludes_zero", "counts"}}]}; a spread is mean, sample std, min, max.
    """
    seeds = list(summaries)
    names = [n for n in SEED_VARIANTS if all(n in summaries[s] for s in seeds)]
    variants = {name: {metric: _spread([_average(summaries[s][name], metric, factor)
                                        for s in seeds])
                       for metric, _, factor in SEED_METRICS} for name in names}
    intervals = {(row["variant"], row["reference"]): row for row in bootstrap}
    differences = []
    for reference in REFERENCES:
        for name in names:
            if name == reference or reference not in names:
                continue
            row: dict[str, Any] = {"variant": name, "reference": reference}
            for metric, _, factor in SEED_METRICS:
                spread = _spread([_average(summaries[s][name], metric, factor)
                                  - _average(summaries[s][reference], metric, factor)
                                  for s in seeds])
                seeds_exclude = spread["min"] > 0 or spread["max"] < 0
                interval = intervals.get((name, reference), {}).get(metric, {})
                bootstrap_excludes = bool(interval.get("excludes_zero", False))
                row[metric] = {**spread, "seeds_exclude_zero": seeds_exclude,
                               "bootstrap_excludes_zero": bootstrap_excludes,
                               "counts": seeds_exclude and bootstrap_excludes}
            differences.append(row)
    return {"seeds": seeds, "variants": variants, "differences": differences}


def seed_spread_markdown(spread: dict[str, Any], labels: dict[str, str], split: str) -> str:
    """``tables/seed_spread.md``: mean ± std [min, max] per variant, then the differences."""
    seeds = ", ".join(str(s) for s in spread["seeds"])
    header = "| variant | " + " | ".join(title for _, title, _ in SEED_METRICS) + " |"
    rule = "|---" * (len(SEED_METRICS) + 1) + "|"

    def cell(value: dict[str, float]) -> str:
        return (f"{value['mean']:.3f} ± {value['std']:.3f} "
                f"[{value['min']:.3f}, {value['max']:.3f}]")

    lines = [f"# Seed spread on {split}", "",
             f"{len(spread['seeds'])} training seeds ({seeds}; the first is the main run's): "
             "every variant below trained from scratch per seed at the same budgets. Mean ± "
             "sample std [min, max] over seeds of the paper-style averages.", "",
             header, rule]
    lines += [f"| {labels[name]} | " + " | ".join(cell(values[m]) for m, _, _ in SEED_METRICS)
              + " |" for name, values in spread["variants"].items()]
    lines += ["", "Differences variant − reference over the seeds. `*` = the difference "
              "counts: the seed range and the main seed's scene-bootstrap 95 % interval both "
              "exclude 0 (`s` only the seeds, `b` only the bootstrap).", "",
              "| variant − reference | " + " | ".join(f"Δ{t}" for _, t, _ in SEED_METRICS)
              + " |", rule]
    for row in spread["differences"]:
        cells = []
        for metric, _, _ in SEED_METRICS:
            value = row[metric]
            mark = ("*" if value["counts"] else "s" if value["seeds_exclude_zero"]
                    else "b" if value["bootstrap_excludes_zero"] else "")
            cells.append(cell(value) + (f" {mark}" if mark else ""))
        lines.append(f"| {labels[row['variant']]} − {labels[row['reference']]} | "
                     + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def write_seed_spread(tables: Path, summaries: dict[int, dict[str, dict[str, Any]]],
                      bootstrap: list[dict[str, Any]], labels: dict[str, str],
                      split: str) -> Path:
    """Write ``tables/seed_spread.md`` and ``.json``; returns the Markdown path."""
    spread = seed_spread(summaries, bootstrap)
    write_text(tables / "seed_spread.json", json.dumps(spread, indent=2))
    write_text(tables / "seed_spread.md", seed_spread_markdown(spread, labels, split))
    return tables / "seed_spread.md"

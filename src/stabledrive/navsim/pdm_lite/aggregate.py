"""Aggregation of pdm-lite terms into the v1 and v2 scores (unofficial NAVSIM-like scores).

v1 = NC * DAC * (5 EP + 5 TTC + 2 C) / 12 and v2 = NC * DAC * DDC * (5 EP + 5 TTC + 2 LK +
2 HC + 2 EC) / 16 (NAVSIM's PDMS / EPDMS structure, see :mod:`stabledrive.navsim.pdm_lite.score`).
Ego progress is normalised NAVSIM's way: by the best of the proposals' progress times their
multipliers (here: the plan and the logged expert), 1 when that best is below the 5 m floor.
v2 terms pass NAVSIM's human filter: a term the expert scores 0 on is 1 for the plan.
"""

from __future__ import annotations

import numpy as np

from stabledrive.navsim.pdm_lite.score import LiteTerms, PDMLiteConfig


def _normalised_progress(progress_m: float, multiplier: float, best_m: float,
                         cfg: PDMLiteConfig) -> float:
    if best_m > cfg.progress_distance_threshold_m:
        return progress_m * multiplier / best_m
    return 1.0 if multiplier > 0 else 0.0


def _product(*values: float) -> float:
    return float(np.prod(values))


def _weighted(values: list[float], weights: tuple[float, ...]) -> float:
    pairs = [(v, w) for v, w in zip(values, weights) if not np.isnan(v)]
    return sum(v * w for v, w in pairs) / sum(w for _, w in pairs)


def combine_scores(plan: LiteTerms, expert: LiteTerms, extended_comfort: float,
                   cfg: PDMLiteConfig) -> dict[str, dict[str, float]]:
    """The v1 and v2 scores of a plan, with the expert as progress reference and human filter.

    Args:
        plan: the plan's terms.
        expert: the logged expert's terms on the same sample.
        extended_comfort: EC of the plan against the previous cycle's (NaN: no previous cycle;
            EC then drops out of the weights, as NAVSIM).
        cfg: settings.

    Returns:
        {"v1": {terms..., "ego_progress", "score"}, "v2": {...}} floats (NaN: unavailable).
    """
    def multiplier(terms: LiteTerms, version: int) -> float:
        parts = [terms.no_at_fault_collision, terms.drivable_area_compliance]
        if version == 2:
            parts.append(terms.driving_direction_compliance)
        return _product(*(p for p in parts if not np.isnan(p)))  # EP ignores unknown terms

    out: dict[str, dict[str, float]] = {}
    for version in (1, 2):
        m_plan, m_expert = multiplier(plan, version), multiplier(expert, version)
        best = max(plan.progress_m * m_plan, expert.progress_m * m_expert)
        ep = _normalised_progress(plan.progress_m, m_plan, best, cfg)
        if version == 1:
            terms = {"no_at_fault_collision": plan.no_at_fault_collision,
                     "drivable_area_compliance": plan.drivable_area_compliance,
                     "ego_progress": ep, "time_to_collision": plan.time_to_collision_v1,
                     "comfort": plan.comfort}
            weighted = _weighted([ep, plan.time_to_collision_v1, plan.comfort], cfg.weights_v1)
            multipliers = [terms["no_at_fault_collision"], terms["drivable_area_compliance"]]
        else:
            expert_ep = _normalised_progress(expert.progress_m, m_expert,
                                             expert.progress_m * m_expert, cfg)
            raw = {"no_at_fault_collision": (plan.no_at_fault_collision,
                                             expert.no_at_fault_collision),
                   "drivable_area_compliance": (plan.drivable_area_compliance,
                                                expert.drivable_area_compliance),
                   "driving_direction_compliance": (plan.driving_direction_compliance,
                                                    expert.driving_direction_compliance),
                   "ego_progress": (ep, expert_ep),
                   "time_to_collision": (plan.time_to_collision_v2, expert.time_to_collision_v2),
                   "lane_keeping": (plan.lane_keeping, expert.lane_keeping),
                   "history_comfort": (plan.history_comfort, expert.history_comfort)}
            terms = {name: (1.0 if cfg.human_penalty_filter and human == 0.0 else value)
                     for name, (value, human) in raw.items()}
            terms["extended_comfort"] = extended_comfort
            weighted = _weighted([terms["ego_progress"], terms["time_to_collision"],
                                  terms["lane_keeping"], terms["history_comfort"],
                                  extended_comfort], cfg.weights_v2)
            multipliers = [terms["no_at_fault_collision"], terms["drivable_area_compliance"],
                           terms["driving_direction_compliance"]]
            if np.isnan(terms["lane_keeping"]):
                weighted = float("nan")  # LK is a scored term, not an optional one like EC
        terms["score"] = _product(*multipliers) * weighted
        out[f"v{version}"] = {k: float(v) for k, v in terms.items()}
    return out


"""``stabledrive eval --protocol pdm-lite``: the pdm-lite score of a split's plans.

pdm-lite is an UNOFFICIAL local approximation of the structure of NAVSIM's PDMS (v1) and EPDMS
(v2) on the bundled nuScenes data (:mod:`stabledrive.navsim.pdm_lite.score`); official NAVSIM
numbers come only from the NAVSIM devkit (``docs/navsim.md``). Every key, table and file name
written here says "lite".

This module wires the cache (ego past and future, agents and their futures), the scene lane
files and the plans to the pure pdm-lite functions, and writes the reports.
"""

from __future__ import annotations

import csv
import io
import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from stabledrive.config import to_dict
from stabledrive.data.cache import PlanningCache
from stabledrive.data.maps import POLYLINE_KINDS, MapSource
from stabledrive.navsim.pdm_lite.score import LiteTerms, PDMLiteConfig, score_trajectories
from stabledrive.navsim.pdm_lite.aggregate import combine_scores
from stabledrive.navsim.pdm_lite.comfort import extended_comfort
from stabledrive.navsim.pdm_lite.map import LaneGeometry, LaneMap
from stabledrive.navsim.pdm_lite.scene import (LiteAgents, agents_at_steps, lidar_path,
                                                progress_path, states_of_paths)
from stabledrive.navsim.tracking import EgoStates
from stabledrive.nuscenes_names import CATEGORIES
from stabledrive.outputs import write_figure, write_text
from stabledrive.progress import progress_bar

DISCLAIMER = ("pdm-lite is an unofficial local approximation of the NAVSIM PDMS/EPDMS "
              "structure on nuScenes data; its numbers are not NAVSIM scores and must not be "
              "reported as such (official numbers: the NAVSIM devkit, see docs/navsim.md)")
V1_TERMS = ("no_at_fault_collision", "drivable_area_compliance", "ego_progress",
            "time_to_collision", "comfort", "score")
V2_TERMS = ("no_at_fault_collision", "drivable_area_compliance",
            "driving_direction_compliance", "ego_progress", "time_to_collision",
            "lane_keeping", "history_comfort", "extended_comfort", "score")
# Centerline chunks for direction and lane keeping: ~1 m spacing.
CENTERLINE_CHUNK_M, CENTERLINE_POINTS = 10.0, 11


@dataclass(frozen=True)
class PDMLitePerSample:
    """Per-sample pdm-lite values of the evaluated samples (N, in the given order; NaN =
    unavailable).

    Attributes:
        sample_tokens, scene_names: (N,) str.
        v1_lite: term -> (N,) float64, the v1 terms and score (``V1_TERMS``).
        v2_lite: term -> (N,) float64, the v2 terms after the human filter and score.
        plan_terms_lite: ``LiteTerms`` field -> (N,) the plan's raw terms (no filter).
        expert_terms_lite: the same for the logged expert (GT) on each sample.
    """

    sample_tokens: NDArray[np.str_]
    scene_names: NDArray[np.str_]
    v1_lite: dict[str, NDArray[np.float64]]
    v2_lite: dict[str, NDArray[np.float64]]
    plan_terms_lite: dict[str, NDArray[np.float64]]
    expert_terms_lite: dict[str, NDArray[np.float64]]


def lane_geometry(source: MapSource | None, scene_name: str, cfg: PDMLiteConfig
                  ) -> LaneGeometry | None:
    """The scene's lane geometry (global frame), None when it has no lane polygons."""
    if source is None:
        return None
    polygons = source.lane_polygons(scene_name)
    if not polygons:
        return None
    chunks = source.chunks(scene_name, CENTERLINE_CHUNK_M, CENTERLINE_POINTS)

    def of_kind(name: str) -> tuple[NDArray[np.float64], ...]:
        return tuple(chunks.points[chunks.kind == POLYLINE_KINDS.index(name)])

    boundaries = of_kind("road_boundary") if cfg.use_road_boundaries else ()
    return LaneGeometry(LaneMap(tuple(polygons), of_kind("lane"), of_kind("lane_connector"),
                                boundaries, tuple(source.drivable_areas(scene_name))),
                        connector_half_width_m=cfg.connector_half_width_m)


def _is_road_user(category: NDArray[np.int64]) -> NDArray[np.bool_]:
    """Vehicles, pedestrians and cyclists (nuPlan AGENT_TYPES); the rest are static objects."""
    names = np.asarray(list(CATEGORIES) + ["unknown"])[np.asarray(category, np.int64)]
    return np.char.startswith(names, "vehicle.") | np.char.startswith(names, "human.")


def _check_plans(plans: NDArray, indices: NDArray[np.int64], cfg: PDMLiteConfig) -> NDArray:
    plans = np.asarray(plans)
    if plans.ndim != 3 or plans.shape[0] != len(indices) or plans.shape[2] != 2:
        raise ValueError(f"plans: expected shape ({len(indices)}, T, 2), got {plans.shape}")
    if plans.shape[1] < cfg.plan_steps:
        raise ValueError(f"plans: pdm-lite scores {cfg.horizon_s} s, i.e. {cfg.plan_steps} "
                         f"steps of {cfg.plan_step_s} s; these plans have {plans.shape[1]}")
    if not np.isfinite(plans).all():
        raise ValueError("plans: contain NaN or inf")
    return plans.astype(np.float64)


def evaluate_pdm_lite(cache: PlanningCache, indices: NDArray[np.int64], plans: NDArray,
                      lane_source: MapSource | None, cfg: PDMLiteConfig = PDMLiteConfig(),
                      show_progress: bool = True) -> tuple[PDMLitePerSample, dict[str, Any]]:
    """pdm-lite of plans (N, T >= 8, 2) of the samples ``indices`` (time-ordered in scenes).

    Args:
        cache: the planning cache.
        indices: (N,) evaluated sample indices (each needs 4 s of GT future and agent futures
            to 4.9 s, e.g. ``evaluation.evaluated_indices``).
        plans: (N, T, 2) selected plans in each sample's current lidar frame [m].
        lane_source: the map of each scene (``map_expansion.map_source_for_cache(cache)``:
            the map expansion or the bundled lanes), or None: the map terms (DAC, DDC, LK) are
            then unavailable.
        cfg: pdm-lite settings.
        show_progress: a progress bar over the samples (only on a terminal).

    Returns:
        (per-sample values, summary dict for ``pdm_lite_metrics.json``).
    """
    idx = np.asarray(indices, dtype=np.int64)
    plans = _check_plans(plans, idx, cfg)
    a = cache.arrays
    eval_arrays = cache.eval_arrays(idx)
    ttc_steps = int(round(max(cfg.ttc_projections_s) / cfg.step_s))
    agent_steps = cfg.num_steps + ttc_steps
    needed_future = int(np.ceil((agent_steps - 1) * cfg.step_s / cfg.plan_step_s - 1e-9))
    short = ~a["ego_future_mask"][idx, :needed_future].all(axis=1)
    if short.any():
        raise ValueError(f"indices: {int(short.sum())} sample(s) lack the {needed_future} "
                         f"future keyframes pdm-lite needs, e.g. "
                         f"{a['sample_token'][idx][short][:3].tolist()}")
    lanes_of: dict[str, LaneGeometry | None] = {}
    scored: dict[int, tuple[LiteTerms, LiteTerms, EgoStates]] = {}
    scene_of = a["scene_name"][idx].astype(str)
    members: dict[str, list[int]] = {}
    for k, scene in enumerate(scene_of.tolist()):  # one pass, not one scan per scene
        members.setdefault(scene, []).append(k)
    bar = progress_bar(show_progress, total=len(idx), desc="pdm-lite (samples)", unit="sample")
    for scene, positions in members.items():  # scenes in order of first appearance
        ks = np.asarray(positions, dtype=np.int64)
        lanes_of[scene] = lane_geometry(lane_source, scene, cfg)
        scored.update(zip(ks.tolist(), _scene_terms(cache, idx[ks], plans[ks], lanes_of[scene],
                                                    agent_steps, cfg)))
        bar.update(len(ks))
    bar.close()
    plan_rows = [scored[k][0] for k in range(len(idx))]
    expert_rows = [scored[k][1] for k in range(len(idx))]
    futures = [scored[k][2] for k in range(len(idx))]
    timestamps = a["timestamp_us"][idx]
    v1: dict[str, list[float]] = {name: [] for name in V1_TERMS}
    v2: dict[str, list[float]] = {name: [] for name in V2_TERMS}
    for k in range(len(idx)):
        gap_s = (timestamps[k] - timestamps[k - 1]) * 1e-6 if k else np.inf
        ec = float("nan")
        if k and eval_arrays.continuous[k] and gap_s <= cfg.extended_comfort_max_gap_s:
            ec = float(extended_comfort(futures[k - 1], futures[k],
                                        int(round(gap_s / cfg.step_s))))
        scores = combine_scores(plan_rows[k], expert_rows[k], ec, cfg)
        for name in V1_TERMS:
            v1[name].append(scores["v1"][name])
        for name in V2_TERMS:
            v2[name].append(scores["v2"][name])
    per = PDMLitePerSample(
        sample_tokens=a["sample_token"][idx].astype(str),
        scene_names=a["scene_name"][idx].astype(str),
        v1_lite={n: np.asarray(v, np.float64) for n, v in v1.items()},
        v2_lite={n: np.asarray(v, np.float64) for n, v in v2.items()},
        plan_terms_lite=_columns(plan_rows),
        expert_terms_lite=_columns(expert_rows))
    return per, summarize_pdm_lite(per, lanes_of, cfg)


def _scene_terms(cache: PlanningCache, indices: NDArray[np.int64], plans: NDArray[np.float64],
                 lanes: LaneGeometry | None, agent_steps: int, cfg: PDMLiteConfig
                 ) -> list[tuple[LiteTerms, LiteTerms, EgoStates]]:
    """Per sample of one scene (``indices``, plans (N, T, 2)): the plan's and the logged
    expert's terms and the plan's future states (for extended comfort), scored together."""
    a = cache.arrays
    paths: list[tuple[NDArray[np.float64], int]] = []
    agents: list[LiteAgents] = []
    lines: list[NDArray[np.float64]] = []
    tracking = cfg.tracking if cfg.track else None
    # Every agent of the scene at once, each with its sample's keyframe times.
    offsets = cache.offsets["agent_counts"]
    rows = np.concatenate([np.arange(offsets[i], offsets[i + 1]) for i in indices])
    owner = np.repeat(np.arange(len(indices)), offsets[indices + 1] - offsets[indices])
    keep = a["agent_num_lidar_pts"][rows] >= cfg.min_agent_lidar_points
    rows, owner = rows[keep], owner[keep]
    times = [_keyframe_times(cache, int(i), cfg) for i in indices]
    everyone = agents_at_steps(
        a["agent_xy"][rows], a["agent_yaw"][rows], a["agent_size"][rows],
        a["agent_future_xy"][rows], a["agent_future_mask"][rows],
        _is_road_user(a["agent_category"][rows]),
        np.stack([future for future, _ in times])[owner], cfg.step_s, agent_steps)
    bounds = np.searchsorted(owner, np.arange(len(indices) + 1))
    for n, (i, plan) in enumerate(zip(indices, plans)):
        future_times, history_times = times[n]
        agents.append(_agent_rows(everyone, slice(bounds[n], bounds[n + 1])))
        expert_plan = a["ego_future_xy"][i][a["ego_future_mask"][i]]
        lines.append(progress_path(expert_plan, cfg.lidar_to_center_m))
        for positions in (plan, expert_plan):
            steps = _steps_to_horizon(future_times[:len(positions)], cfg.horizon_s)
            paths.append(lidar_path(positions[:steps], future_times[:steps],
                                    a["ego_history_xy"][i], history_times,
                                    a["ego_history_mask"][i], cfg.horizon_s, cfg.step_s))
    trajectories = states_of_paths(paths, cfg.step_s, cfg.rear_axle_to_lidar_m,
                                   cfg.min_moving_speed_mps, tracking)
    states = [trajectory for trajectory, _ in trajectories]
    past = [history for _, history in trajectories]
    sample_of = np.repeat(np.arange(len(indices)), 2)  # plan, expert of each sample
    terms = score_trajectories(states, past, sample_of, agents, lanes,
                               a["lidar2global"][np.asarray(indices)], lines, cfg)
    return [(terms[2 * n], terms[2 * n + 1], states[2 * n].slice_steps(past[2 * n]))
            for n in range(len(indices))]


def _agent_rows(agents: LiteAgents, rows: slice) -> LiteAgents:
    return LiteAgents(agents.xy[rows], agents.heading[rows], agents.speed[rows],
                      agents.valid[rows], agents.length[rows], agents.width[rows],
                      agents.is_agent[rows])


def _keyframe_times(cache: PlanningCache, i: int, cfg: PDMLiteConfig
                    ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Times [s] of sample ``i``'s T future and Hh past keyframes relative to it (the real
    keyframe times where ``cfg.keyframe_times`` and the keyframe exists, else the grid)."""
    a = cache.arrays
    T, Hh = a["ego_future_mask"].shape[1], a["ego_history_mask"].shape[1]
    future = cfg.plan_step_s * np.arange(1, T + 1)
    past = -cfg.plan_step_s * np.arange(1, Hh + 1)
    if not cfg.keyframe_times:
        return future, past
    stamps = a["timestamp_us"]
    ahead = np.minimum(i + np.arange(1, T + 1), len(stamps) - 1)
    behind = np.maximum(i - np.arange(1, Hh + 1), 0)
    real_future = (stamps[ahead] - stamps[i]) * 1e-6
    real_past = (stamps[behind] - stamps[i]) * 1e-6
    future = np.where(a["ego_future_mask"][i], real_future, future)
    past = np.where(a["ego_history_mask"][i], real_past, past)
    return future, past


def _steps_to_horizon(times: NDArray[np.float64], horizon_s: float) -> int:
    """Plan steps up to and including the first that reaches the horizon (all if none)."""
    reached = np.nonzero(times >= horizon_s - 1e-9)[0]
    return int(reached[0]) + 1 if len(reached) else len(times)


def _columns(rows: list[LiteTerms]) -> dict[str, NDArray[np.float64]]:
    names = LiteTerms.__dataclass_fields__
    return {n: np.asarray([getattr(r, n) for r in rows], np.float64) for n in names}


def _mean(values: NDArray[np.float64]) -> dict[str, float | int | None]:
    known = values[~np.isnan(values)]
    return {"mean": float(known.mean()) if len(known) else None, "count": int(len(known))}


def summarize_pdm_lite(per: PDMLitePerSample, lanes_of: dict[str, LaneGeometry | None],
                       cfg: PDMLiteConfig) -> dict[str, Any]:
    """Means (over the samples where a value is available) with their sample counts."""
    without = sorted(s for s, g in lanes_of.items() if g is None)
    return {
        "protocol": "pdm-lite (unofficial)",
        "official": False,
        "disclaimer": DISCLAIMER,
        "num_samples": int(len(per.sample_tokens)),
        "ego_motion_lite": "kinematic bicycle tracking the plan" if cfg.track
        else "plan interpolated (spline path, monotone progress), not tracked",
        "v1_lite": {name: _mean(values) for name, values in per.v1_lite.items()},
        "v2_lite": {name: _mean(values) for name, values in per.v2_lite.items()},
        "plan_terms_lite": {n: _mean(v) for n, v in per.plan_terms_lite.items()},
        "expert_terms_lite": {n: _mean(v) for n, v in per.expert_terms_lite.items()},
        "map_lite": {"scenes_with_lane_polygons": sorted(set(lanes_of) - set(without)),
                     "scenes_without_lane_polygons": without,
                     "scenes_with_road_area": sorted(s for s, g in lanes_of.items()
                                                     if g is not None and g.uses_road_area),
                     "note": "without lane polygons DAC, DDC and LK are unavailable (NaN), "
                             "and so are the scores that need them"},
        "pdm_lite_config": to_dict(cfg),
        "notes_lite": {
            "v1_lite.score": "NC * DAC * (5 EP + 5 TTC + 2 C) / 12",
            "v2_lite.score": "NC * DAC * DDC * (5 EP + 5 TTC + 2 LK + 2 HC + 2 EC) / 16, terms "
                             "after NAVSIM's human filter; EC leaves the weights where there "
                             "is no previous cycle; no traffic-light term (no data)",
            "ego_progress": "normalised by the best of {logged expert, plan} progress along "
                            "the expert's path (NAVSIM: PDM-Closed along the route)",
            "drivable_area": "lane polygons + lane-connector centerlines buffered by "
                             f"{cfg.connector_half_width_m} m + (where it covers the lanes) the "
                             "region inside the road-boundary rings + the map expansion's "
                             "drivable-area polygons (the bundled lanes files have none)",
        },
    }


def markdown_pdm_lite(name: str, summary: dict[str, Any], meta: dict[str, Any]) -> str:
    """A Markdown report of one pdm-lite run (every heading says lite / unofficial)."""
    lines = [f"# pdm-lite (unofficial, not NAVSIM PDMS): {name}", "", f"> {DISCLAIMER}", ""]
    lines += [f"- {key}: `{value}`" for key, value in meta.items()]
    lines += [f"- samples: {summary['num_samples']}; ego motion: {summary['ego_motion_lite']}",
              f"- scenes without lane polygons: "
              f"{summary['map_lite']['scenes_without_lane_polygons'] or 'none'}", ""]
    for version, terms in (("v1_lite", V1_TERMS), ("v2_lite", V2_TERMS)):
        lines += [f"## {version} (unofficial)", "", "| term | mean | samples |", "|---|---|---|"]
        for term in terms:
            entry = summary[version][term]
            mean = "unavailable" if entry["mean"] is None else f"{entry['mean']:.4f}"
            lines.append(f"| {term} | {mean} | {entry['count']} |")
        lines.append("")
    lines += ["## Expert (logged GT) terms, lite", "", "| term | mean | samples |", "|---|---|---|"]
    for term, entry in summary["expert_terms_lite"].items():
        mean = "unavailable" if entry["mean"] is None else f"{entry['mean']:.4f}"
        lines.append(f"| {term} | {mean} | {entry['count']} |")
    return "\n".join(lines) + "\n"


def per_sample_csv_pdm_lite(per: PDMLitePerSample) -> str:
    """CSV text: one row per sample, columns ``v1_lite.*``, ``v2_lite.*``, ``plan_lite.*``,
    ``expert_lite.*``."""
    groups = {"v1_lite": per.v1_lite, "v2_lite": per.v2_lite, "plan_lite": per.plan_terms_lite,
              "expert_lite": per.expert_terms_lite}
    header = ["sample_token", "scene_name"] + [f"{g}.{n}" for g, d in groups.items() for n in d]
    buffer = io.StringIO()
    writer = csv.writer(buffer)
    writer.writerow(header)
    for k, token in enumerate(per.sample_tokens):
        writer.writerow([token, per.scene_names[k]] + [
            "" if np.isnan(d[n][k]) else f"{d[n][k]:.6g}" for d in groups.values() for n in d])
    return buffer.getvalue()


def write_pdm_lite_report(out: str | Path, name: str, per: PDMLitePerSample,
                          summary: dict[str, Any], meta: dict[str, Any]) -> Path:
    """Write ``pdm_lite_metrics.md``, ``pdm_lite_per_sample.csv``, ``pdm_lite_terms.png`` and,
    last, ``pdm_lite_metrics.json`` into ``out``."""
    out = Path(out)
    write_text(out / "pdm_lite_metrics.md", markdown_pdm_lite(name, summary, meta))
    write_text(out / "pdm_lite_per_sample.csv", per_sample_csv_pdm_lite(per))
    _plot_terms(out / "pdm_lite_terms.png", name, summary)
    record = {"name": name, "meta": meta, **summary}
    write_text(out / "pdm_lite_metrics.json", json.dumps(record, indent=2))
    return out


def _plot_terms(path: Path, name: str, summary: dict[str, Any]) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(11, 3.8))
    for axis, (version, terms) in zip(axes, (("v1_lite", V1_TERMS), ("v2_lite", V2_TERMS))):
        values = [summary[version][t]["mean"] for t in terms]
        axis.bar(range(len(terms)), [np.nan if v is None else v for v in values])
        axis.set_xticks(range(len(terms)), terms, rotation=60, ha="right", fontsize=7)
        axis.set_ylim(0, 1.05)
        axis.set_title(f"{version} terms (unofficial)", fontsize=9)
    fig.suptitle(f"pdm-lite, unofficial (not NAVSIM PDMS): {name}", fontsize=10)
    fig.tight_layout()
    write_figure(fig, path, dpi=110)
    plt.close(fig)

"""Tables, figures and ``summary.md`` of a reproduce run (see ``stabledrive.reproduce``)."""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from stabledrive.evaluation.cost import InferenceCost, cost_table
from stabledrive.data.cache import PlanningCache
from stabledrive.plots.figures import (STAGE_NAMES, plot_alpha_sweep, plot_cross_cycle_drift,
                                       plot_history_weights)
from stabledrive.evaluation.reports import atomic_write_text, both_styles, write_comparison
from stabledrive.reproduce.plan import (CV_VARIANTS, LABELS, MAIN_VARIANTS, REFERENCES, Fold,
                                       mean_and_spread)

if TYPE_CHECKING:
    from stabledrive.models.runner import RunResult
    from stabledrive.reproduce.run import Reproduction

TABLES = {
    "main_comparison": ("Main comparison on {split}",
                        ("constant-velocity", "stationary", "no_memory", "momad", "t0",
                         "stabledrive")),
    "component_ablation": ("Component ablation on {split}",
                           ("momad", "t0", "t1_off", "stabledrive")),
    "panel_a_train_retire_midpoint": ("Train–retire / midpoint (panel A) on {split}",
                                      ("t0", "t1_on", "t1_off", "stabledrive")),
    "history_length": ("History length (SMM, T0 protocol) on {split}",
                       ("t0", "smm_2f", "smm_4f")),
}


def _rows(labels: dict[str, str], summaries: dict[str, dict], names: tuple[str, ...]
          ) -> list[tuple[str, dict]]:
    return [(labels[n], summaries[n]) for n in names if n in summaries]


def _write_table(tables: Path, key: str, title: str, rows: list[tuple[str, dict]],
                 spread: dict | None = None, note: str = "") -> Path:
    atomic_write_text(tables / f"{key}.md", both_styles(title, rows, spread, note))
    payload = {label: {"reporting": s["reporting"], "per_step": s["per_step"],
                       "num_samples": s["num_samples"]} for label, s in rows}
    if spread:
        payload = {"mean": payload, "std": {k: spread[k] for k in spread}}
    atomic_write_text(tables / f"{key}.json", json.dumps(payload, indent=2))
    return tables / f"{key}.md"


def _stage_of_samples(cache: PlanningCache, indices: np.ndarray) -> list[str]:
    """GT motion stage at the first future step (from the ego future; evaluation-side only)."""
    a = cache.arrays
    step = cache.data_config.step_s
    prev_y = np.where(a["ego_history_mask"][indices, 0], a["ego_history_xy"][indices, 0, 1],
                      np.nan)
    y1 = a["ego_future_xy"][indices, 0, 1]
    v0 = -prev_y / step
    v1 = y1 / step
    accel = (v1 - v0) / step
    out = []
    for v, acc in zip(v1, accel):
        if abs(v) < 0.5:
            out.append(STAGE_NAMES[0])
        elif np.isfinite(acc) and acc > 0.5:
            out.append(STAGE_NAMES[1])
        elif np.isfinite(acc) and acc < -0.5:
            out.append(STAGE_NAMES[3])
        else:
            out.append(STAGE_NAMES[2])
    return out


def _figures(run: "Reproduction", cache: PlanningCache, fold: "Fold",
             results: dict[str, "RunResult"], summaries: dict[str, dict],
             variants: dict[str, tuple[Path, bool]]) -> dict[str, Path]:

    figures = run.run_dir / "figures"
    figures.mkdir(parents=True, exist_ok=True)
    out: dict[str, Path] = {}
    dirs = [run.run_dir / fold.name / "eval" / n for n in (*REFERENCES, *MAIN_VARIANTS)
            if n in summaries]
    write_comparison(dirs, figures / "comparison",
                     [LABELS[n] for n in (*REFERENCES, *MAIN_VARIANTS) if n in summaries])
    out["per_horizon_curves"] = figures / "comparison" / "comparison.png"

    # Cross-cycle drift: the first evaluation scene, a frame a third of the way in.
    first = results["stabledrive"]
    scene_ids = cache.arrays["scene_id"][first.indices]
    scene = first.indices[scene_ids == scene_ids[0]]
    center = min(len(scene) - 2, max(1, len(scene) // 3))
    runs = {LABELS[n]: results[n].plans[: len(scene)] for n in ("momad", "stabledrive")}
    out["cross_cycle_drift"] = plot_cross_cycle_drift(
        runs, cache.arrays["lidar2global"][scene], cache.arrays["ego_future_xy"][scene], center,
        figures / "cross_cycle_drift.png",
        f"Cross-cycle drift, {cache.arrays['scene_name'][scene[0]]} around frame {center}")

    # SMM history weights for samples in different GT motion stages.
    valid = np.nonzero(first.history_valid)[0]
    stages = _stage_of_samples(cache, first.indices[valid])
    picked = []
    for stage in STAGE_NAMES:
        for k, s in zip(valid, stages):
            if s == stage:
                picked.append((k, s))
                break
    if picked:
        rows = np.asarray([k for k, _ in picked])
        commands = cache.arrays["command"][first.indices[rows]].astype(np.int64)
        out["smm_history_weights"] = plot_history_weights(
            first.history_weights[rows], commands, [s for _, s in picked],
            [str(t) for t in first.sample_tokens[rows]], figures / "smm_history_weights.png")

    # Alpha sweep (analysis only).
    alphas = sorted(float(k.split("_")[1]) for k in summaries if k.startswith("alpha_"))
    if alphas:
        out["alpha_sweep"] = plot_alpha_sweep(
            alphas, [summaries[f"alpha_{a:.2f}"] for a in alphas],
            run.cfg.reproduce.midpoint_alpha, figures / "alpha_sweep.png")

    # Training dynamics: SMM-only vs MSTS branches.
    try:
        from stabledrive.plots.training import plot_training_dynamics
    except ImportError:  # pragma: no cover - shipped with the package
        return out
    train = run.run_dir / fold.name / "train"
    out["training_dynamics"] = plot_training_dynamics(
        train / "t0_smm" / "train_log.csv", train / "t1_msts" / "train_log.csv",
        figures / "training_dynamics.png")
    return out


def _cv_tables(run: "Reproduction", cv: dict[str, Any], tables: Path) -> Path:

    names = [n for n in (*REFERENCES, *CV_VARIANTS)]
    rows, spread = [], {}
    for name in names:
        per = [f["summaries"][name] for f in cv.values() if name in f["summaries"]]
        if not per:
            continue
        mean, std = mean_and_spread(per)
        rows.append((LABELS[name], mean))
        spread[LABELS[name]] = std
    folds = "; ".join(f"{k}: eval {', '.join(v['eval'])}" for k, v in cv.items())
    note = (f"{len(cv)}-fold scene-level cross-validation over all scenes; each fold trains its "
            f"own variants. Mean ± sample std over folds. Folds: {folds}.")
    return _write_table(tables, "cross_validation", "Cross-validation (all scenes)", rows,
                        spread, note)


def write_outputs(run: "Reproduction", cache: PlanningCache, fold: "Fold",
                  variants: dict[str, tuple[Path, bool]], summaries: dict[str, dict],
                  lt_summaries: dict[str, dict], lt_note: str, results: dict[str, "RunResult"],
                  costs: list[InferenceCost], cv: dict[str, Any] | None, started: str) -> Path:
    """Write every table (Markdown + JSON), every figure and ``summary.md``; returns it."""

    tables = run.run_dir / "tables"
    tables.mkdir(parents=True, exist_ok=True)
    split = fold.eval if isinstance(fold.eval, str) else ", ".join(fold.eval)
    written = {}
    for key, (title, names) in TABLES.items():
        written[key] = _write_table(tables, key, title.format(split=split),
                                    _rows(LABELS, summaries, names))
    lt_rows = _rows(LABELS, lt_summaries, (*REFERENCES, *MAIN_VARIANTS))
    written["lt_subset"] = _write_table(tables, "lt_subset", f"LT-nuScenes subset of {split}",
                                        lt_rows, note=f"LT curation: {lt_note}.")
    alphas = sorted(k for k in summaries if k.startswith("alpha_"))
    written["alpha_sweep"] = _write_table(
        tables, "alpha_sweep", "Alpha sweep (analysis only; deployed alpha = "
        f"{run.cfg.reproduce.midpoint_alpha})", [(k, summaries[k]) for k in alphas])
    cost_md = ("# Inference cost (panel B)\n\nOne planning cycle at batch 1 on this machine "
               f"({costs[0].device}); memory valid. {costs[0].memory_method}. FLOPs counted by "
               "torch.utils.flop_counter (matmul/conv/attention).\n\n" + cost_table(costs) + "\n")
    atomic_write_text(tables / "cost.md", cost_md)
    written["panel_b_inference_cost"] = tables / "cost.md"
    if cv:
        written["cross_validation"] = _cv_tables(run, cv, tables)
        atomic_write_text(tables / "cross_validation_folds.json", json.dumps(cv, indent=2))
    figures = _figures(run, cache, fold, results, summaries, variants)

    same = {c.name: (c.parameters, c.flops, c.num_state_dict_keys) for c in costs}
    check_names = [LABELS[n] for n in ("t0", "t1_off", "stabledrive")]
    identical = len({same[n] for n in check_names if n in same}) == 1
    lines = [
        "# StableDrive reproduction", "",
        f"- started {started}, finished {time.strftime('%Y-%m-%d %H:%M:%S %Z')}",
        f"- command: `stabledrive reproduce --out {run.run_dir}` (config in `config.json`)",
        f"- data: {cache.manifest['version']} at `{cache.manifest['dataroot']}` "
        f"(cache key {cache.manifest['cache_key']})",
        f"- main fold: train `{fold.train}`, evaluate `{fold.eval}`",
        f"- T0, T1-off and StableDrive have identical parameters, FLOPs and state-dict keys: "
        f"{identical}", "",
        "## Tables", ""]
    for key, path in written.items():
        lines.append(f"- [{key}]({path.relative_to(run.run_dir)})")
    lines += ["", "## Figures", ""]
    for key, path in figures.items():
        lines.append(f"- [{key}]({path.relative_to(run.run_dir)})")
    lines += ["", "## Stage timings (s)", "", "| stage | seconds |", "|---|---|"]
    lines += [f"| {k} | {v} |" for k, v in run.timings.items()]
    lines += ["", "## Main comparison", "", (tables / "main_comparison.md").read_text()]
    summary = run.run_dir / "summary.md"
    atomic_write_text(summary, "\n".join(lines) + "\n")
    return summary

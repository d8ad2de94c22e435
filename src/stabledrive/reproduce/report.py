"""Tables, figures and ``summary.md`` of a reproduce run (see ``stabledrive.reproduce``)."""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from stabledrive.data.cache import PlanningCache
from stabledrive.evaluation.cost import InferenceCost, cost_table
from stabledrive.evaluation.evaluate import PerSample
from stabledrive.evaluation.reports import both_styles, write_comparison
from stabledrive.outputs import write_text
from stabledrive.plots.figures import (STAGE_NAMES, plot_alpha_sweep, plot_cross_cycle_drift,
                                       plot_history_weights)
from stabledrive.reproduce.differences import concatenate, differences_table, paired_differences
from stabledrive.reproduce.plan import (LABELS, MAIN_VARIANTS, REFERENCES, Fold, mean_and_spread,
                                        smm_init_note)

if TYPE_CHECKING:
    from stabledrive.models.runner import RunResult
    from stabledrive.reproduce.run import FoldEvaluation, Reproduction

TABLES = {
    "main_comparison": ("Main comparison on {split}",
                        ("constant-velocity", "stationary", "no_memory", "momad", "t0",
                         "stabledrive")),
    "component_ablation": ("Component ablation on {split}",
                           ("momad", "t0", "t1_off", "stabledrive")),
    "panel_a_train_retire_midpoint": ("Train–retire / midpoint (panel A) on {split}",
                                      ("t0", "t1_on", "t1_off", "stabledrive")),
    "history_length": ("History length (full pipeline per n: SMM-init → T0, T1 → retire → "
                       "midpoint) on {split}",
                       ("stabledrive", "stabledrive_2f", "stabledrive_4f", "t0", "smm_2f",
                        "smm_4f")),
}
HISTORY_NOTE = ("The midpoint rows (StableDrive, n = 1, 2, 4) are the comparison (paper Table "
                "VIII); the T0-only rows are the SMM-only endpoint of each n-frame pipeline.")
#: Cross-validation tables: the main comparison's variants and the history study's.
CV_TABLES = {
    "cross_validation": ("Cross-validation (all scenes)",
                         ("constant-velocity", "stationary", "no_memory", "momad", "t0",
                          "t1_off", "stabledrive")),
    "cross_validation_history": ("Cross-validation (all scenes): history length, full pipeline "
                                 "per n", ("stabledrive", "stabledrive_2f", "stabledrive_4f",
                                           "t0", "smm_2f", "smm_4f")),
}


def _rows(labels: dict[str, str], summaries: dict[str, dict], names: tuple[str, ...]
          ) -> list[tuple[str, dict]]:
    return [(labels[n], summaries[n]) for n in names if n in summaries]


def _write_table(run: "Reproduction", tables: Path, key: str, title: str,
                 summaries: dict[str, dict], names: tuple[str, ...],
                 per_sample: dict[str, PerSample], spread: dict | None = None,
                 note: str = "") -> Path:
    """One comparison table (both styles) with its paired bootstrap differences (md + json)."""
    rc = run.cfg.reproduce
    rows = _rows(LABELS, summaries, names)
    differences = paired_differences(per_sample, names, num_resamples=rc.bootstrap_resamples,
                                     seed=rc.bootstrap_seed)
    text = both_styles(title, rows, spread, note)
    block = differences_table(differences, LABELS, rc.bootstrap_resamples, rc.bootstrap_seed)
    write_text(tables / f"{key}.md", text + ("\n" + block if block else ""))
    payload: dict[str, Any] = {label: {"reporting": s["reporting"], "per_step": s["per_step"],
                                       "num_samples": s["num_samples"]} for label, s in rows}
    if spread:
        payload = {"mean": payload, "std": {k: spread[k] for k in spread}}
    payload["paired_differences"] = differences
    write_text(tables / f"{key}.json", json.dumps(payload, indent=2))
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


def _cv_tables(run: "Reproduction", cv: dict[str, tuple[Fold, "FoldEvaluation"]],
               tables: Path, note: str) -> dict[str, Path]:
    """Fold means ± std, and differences pooled over the held-out scenes of all folds."""
    written = {}
    folds = "; ".join(f"{k}: eval {', '.join(fold.eval)}" for k, (fold, _) in cv.items())
    for key, (title, names) in CV_TABLES.items():
        means, spread, pooled = {}, {}, {}
        for name in names:
            parts = [e for _, e in cv.values() if name in e.summaries]
            if not parts:
                continue
            means[name], spread[LABELS[name]] = mean_and_spread([e.summaries[name]
                                                                 for e in parts])
            pooled[name] = concatenate([e.per_sample[name] for e in parts])
        text = (f"{len(cv)}-fold scene-level cross-validation over all scenes; each fold trains "
                f"its own variants. Mean ± sample std over folds. Paired differences pool the "
                f"held-out samples of all folds (each scene once). Folds: {folds}. {note}")
        written[key] = _write_table(run, tables, key, title, means, names, pooled, spread, text)
    return written


def write_outputs(run: "Reproduction", cache: PlanningCache, fold: "Fold",
                  variants: dict[str, tuple[Path, bool]], evaluation: "FoldEvaluation",
                  lt_note: str, costs: list[InferenceCost],
                  cv: dict[str, tuple[Fold, "FoldEvaluation"]] | None, started: str) -> Path:
    """Write every table (Markdown + JSON), every figure and ``summary.md``; returns it."""

    tables = run.run_dir / "tables"
    tables.mkdir(parents=True, exist_ok=True)
    split = fold.eval if isinstance(fold.eval, str) else ", ".join(fold.eval)
    summaries = evaluation.summaries
    init_note = smm_init_note(run.cfg.reproduce.smm_init_steps)
    written = {}
    for key, (title, names) in TABLES.items():
        note = f"{HISTORY_NOTE} {init_note}" if key == "history_length" else init_note
        written[key] = _write_table(run, tables, key, title.format(split=split), summaries,
                                    names, evaluation.per_sample, note=note)
    written["lt_subset"] = _write_table(
        run, tables, "lt_subset", f"LT-nuScenes subset of {split}", evaluation.lt_summaries,
        (*REFERENCES, *MAIN_VARIANTS), evaluation.lt_per_sample,
        note=f"LT curation: {lt_note}. {init_note}")
    alphas = tuple(sorted(k for k in summaries if k.startswith("alpha_")))
    labels = dict(LABELS, **{k: k for k in alphas})
    write_text(tables / "alpha_sweep.md", both_styles(
        "Alpha sweep (analysis only; deployed alpha = "
        f"{run.cfg.reproduce.midpoint_alpha})", _rows(labels, summaries, alphas)))
    write_text(tables / "alpha_sweep.json", json.dumps(
        {k: {"reporting": summaries[k]["reporting"], "per_step": summaries[k]["per_step"],
             "num_samples": summaries[k]["num_samples"]} for k in alphas}, indent=2))
    written["alpha_sweep"] = tables / "alpha_sweep.md"
    cost_md = ("# Inference cost (panel B)\n\nOne planning cycle at batch 1 on this machine "
               f"({costs[0].device}); memory valid. {costs[0].memory_method}. FLOPs counted by "
               "torch.utils.flop_counter (matmul/conv/attention).\n\n" + cost_table(costs) + "\n")
    write_text(tables / "cost.md", cost_md)
    written["panel_b_inference_cost"] = tables / "cost.md"
    if cv:
        cv_init = smm_init_note(run.cfg.reproduce.cv_smm_init_steps)
        written.update(_cv_tables(run, cv, tables, cv_init))
        write_text(tables / "cross_validation_folds.json", json.dumps(
            {name: {"train": list(f.train), "eval": list(f.eval), "summaries": e.summaries}
             for name, (f, e) in cv.items()}, indent=2))
    figures = _figures(run, cache, fold, evaluation.results, summaries, variants)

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
        f"- SMM initialisation: {init_note}",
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
    write_text(summary, "\n".join(lines) + "\n")
    return summary

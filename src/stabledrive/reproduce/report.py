"""Tables, figures and ``summary.md`` of a reproduce run (see ``stabledrive.reproduce``).

Reads what the stages (``run``) produced, handed over as data (``ReportInputs``,
``FoldEvaluation``, costs); imports nothing of ``run``.
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from stabledrive.config import StableDriveConfig
from stabledrive.data.cache import PlanningCache
from stabledrive.evaluation.cost import CycleCost, InferenceCost, cost_table, parts_table
from stabledrive.evaluation.evaluate import PerSample
from stabledrive.evaluation.reports import both_styles, write_comparison
from stabledrive.outputs import write_text
from stabledrive.plots.figures import (STAGE_NAMES, plot_alpha_sweep, plot_cross_cycle_drift,
                                       plot_history_weights)
from stabledrive.reproduce.differences import concatenate, differences_table, paired_differences
from stabledrive.reproduce.plan import (HISTORY_VARIANTS, LABELS, MAIN_VARIANTS, REFERENCES, Fold,
                                        mean_and_spread, smm_init_note)

from stabledrive.models.runner import RunResult

__all__ = ["FoldEvaluation", "ReportInputs", "SMOKE_NOTE", "camera_summary",
           "cost_parts_markdown", "perception_table", "write_outputs"]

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
SMOKE_NOTE = ("**A smoke test, not a result.** The camera planner trains and is evaluated on "
              "the same frames ({scenes}: the only scene whose every frame has all six camera "
              "images here), at smoke budgets. The numbers show that the pipeline runs end to "
              "end (images -> perception -> planner -> protocol) and how the variants behave on "
              "their own training frames; they say nothing about generalisation and are not "
              "comparable with the paper's or with the oracle planner's held-out numbers.")


@dataclass(frozen=True)
class ReportInputs:
    """What every table of a run needs besides its results.

    Attributes:
        run_dir: RUN_DIR (tables, figures and ``summary.md`` go under it).
        cfg: the run's resolved config.
        timings: stage -> seconds so far (``timings.json``).
    """

    run_dir: Path
    cfg: StableDriveConfig
    timings: dict[str, float]


@dataclass
class FoldEvaluation:
    """What evaluating one fold gave, per variant name.

    Attributes:
        summaries: the ``metrics.json`` summary of every variant (and reference planner).
        per_sample: their per-sample values (the paired bootstrap resamples these).
        lt_summaries, lt_per_sample: the same on the LT subset (main fold only).
        results: the sequential runs of the trained variants.
    """

    summaries: dict[str, dict] = field(default_factory=dict)
    per_sample: dict[str, PerSample] = field(default_factory=dict)
    lt_summaries: dict[str, dict] = field(default_factory=dict)
    lt_per_sample: dict[str, PerSample] = field(default_factory=dict)
    results: dict[str, RunResult] = field(default_factory=dict)


def _rows(labels: dict[str, str], summaries: dict[str, dict], names: tuple[str, ...]
          ) -> list[tuple[str, dict]]:
    return [(labels[n], summaries[n]) for n in names if n in summaries]


def _write_table(inputs: ReportInputs, tables: Path, key: str, title: str,
                 summaries: dict[str, dict], names: tuple[str, ...],
                 per_sample: dict[str, PerSample], spread: dict | None = None,
                 note: str = "") -> Path:
    """One comparison table (both styles) with its paired bootstrap differences (md + json)."""
    rc = inputs.cfg.reproduce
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


def _figures(inputs: ReportInputs, cache: PlanningCache, fold: Fold,
             results: dict[str, RunResult], summaries: dict[str, dict],
             variants: dict[str, tuple[Path, bool]]) -> dict[str, Path]:

    figures = inputs.run_dir / "figures"
    figures.mkdir(parents=True, exist_ok=True)
    out: dict[str, Path] = {}
    dirs = [inputs.run_dir / fold.name / "eval" / n for n in (*REFERENCES, *MAIN_VARIANTS)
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
            inputs.cfg.reproduce.midpoint_alpha, figures / "alpha_sweep.png")

    # Training dynamics: SMM-only vs MSTS branches.
    try:
        from stabledrive.plots.training import plot_training_dynamics
    except ImportError:  # pragma: no cover - shipped with the package
        return out
    train = inputs.run_dir / fold.name / "train"
    out["training_dynamics"] = plot_training_dynamics(
        train / "t0_smm" / "train_log.csv", train / "t1_msts" / "train_log.csv",
        figures / "training_dynamics.png")
    return out


def _cv_tables(inputs: ReportInputs, cv: dict[str, tuple[Fold, FoldEvaluation]],
               tables: Path, note: str) -> dict[str, Path]:
    """Fold means ± std, and differences pooled over the held-out scenes of all folds."""
    written = {}
    folds = "; ".join(f"{k}: eval {', '.join(fold.eval)}" for k, (fold, _) in cv.items())
    studied = any(name in evaluation.summaries for _, evaluation in cv.values()
                  for name in HISTORY_VARIANTS)
    for key, (title, names) in CV_TABLES.items():
        if key == "cross_validation_history" and not studied:
            continue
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
        written[key] = _write_table(inputs, tables, key, title, means, names, pooled, spread, text)
    return written


def write_outputs(inputs: ReportInputs, cache: PlanningCache, fold: Fold,
                  variants: dict[str, tuple[Path, bool]], evaluation: FoldEvaluation,
                  lt_note: str, costs: list[InferenceCost],
                  cv: dict[str, tuple[Fold, FoldEvaluation]] | None, started: str,
                  seed_spread: Path | None = None) -> Path:
    """Write every table (Markdown + JSON), every figure and ``summary.md``; returns it
    (``seed_spread``: the seed study's table, written by the caller, listed too)."""

    tables = inputs.run_dir / "tables"
    tables.mkdir(parents=True, exist_ok=True)
    split = fold.eval if isinstance(fold.eval, str) else ", ".join(fold.eval)
    summaries = evaluation.summaries
    init_note = smm_init_note(inputs.cfg.reproduce.smm_init_steps)
    written = {}
    # Without the history study (reproduce.history_frames = [1]) there is no history table.
    studied = any(name in summaries for name in HISTORY_VARIANTS)
    for key, (title, names) in TABLES.items():
        if key == "history_length" and not studied:
            continue
        note = f"{HISTORY_NOTE} {init_note}" if key == "history_length" else init_note
        written[key] = _write_table(inputs, tables, key, title.format(split=split), summaries,
                                    names, evaluation.per_sample, note=note)
    written["lt_subset"] = _write_table(
        inputs, tables, "lt_subset", f"LT-nuScenes subset of {split}", evaluation.lt_summaries,
        (*REFERENCES, *MAIN_VARIANTS), evaluation.lt_per_sample,
        note=f"LT curation: {lt_note}. {init_note}")
    alphas = tuple(sorted(k for k in summaries if k.startswith("alpha_")))
    labels = dict(LABELS, **{k: k for k in alphas})
    write_text(tables / "alpha_sweep.md", both_styles(
        "Alpha sweep (analysis only; deployed alpha = "
        f"{inputs.cfg.reproduce.midpoint_alpha})", _rows(labels, summaries, alphas)))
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
        cv_init = smm_init_note(inputs.cfg.reproduce.cv_smm_init_steps)
        written.update(_cv_tables(inputs, cv, tables, cv_init))
        write_text(tables / "cross_validation_folds.json", json.dumps(
            {name: {"train": list(f.train), "eval": list(f.eval), "summaries": e.summaries}
             for name, (f, e) in cv.items()}, indent=2))
    if seed_spread is not None:
        written["seed_spread"] = seed_spread
    figures = _figures(inputs, cache, fold, evaluation.results, summaries, variants)

    same = {c.name: (c.parameters, c.flops, c.num_state_dict_keys) for c in costs}
    check_names = [LABELS[n] for n in ("t0", "t1_off", "stabledrive")]
    identical = len({same[n] for n in check_names if n in same}) == 1
    lines = [
        "# StableDrive reproduction", "",
        f"- started {started}, finished {time.strftime('%Y-%m-%d %H:%M:%S %Z')}",
        f"- command: `stabledrive reproduce --out {inputs.run_dir}` (config in `config.json`)",
        f"- data: {cache.manifest['version']} at `{cache.manifest['dataroot']}` "
        f"(cache key {cache.manifest['cache_key']})",
        f"- main fold: train `{fold.train}`, evaluate `{fold.eval}`",
        f"- SMM initialisation: {init_note}",
        f"- T0, T1-off and StableDrive have identical parameters, FLOPs and state-dict keys: "
        f"{identical}", "",
        "## Tables", ""]
    for key, path in written.items():
        lines.append(f"- [{key}]({path.relative_to(inputs.run_dir)})")
    lines += ["", "## Figures", ""]
    for key, path in figures.items():
        lines.append(f"- [{key}]({path.relative_to(inputs.run_dir)})")
    lines += ["", "## Stage timings (s)", "", "| stage | seconds |", "|---|---|"]
    lines += [f"| {k} | {v} |" for k, v in inputs.timings.items()]
    lines += ["", "## Main comparison", "", (tables / "main_comparison.md").read_text()]
    summary = inputs.run_dir / "summary.md"
    write_text(summary, "\n".join(lines) + "\n")
    return summary


def cost_parts_markdown(costs: list[CycleCost]) -> str:
    """``tables/cost_parts.md`` of a camera run: the per-part table and the memory's share."""
    share = {c.cycle.name: c.memory_share() for c in costs}
    lines = ["# Inference cost of the camera cycle, per part", "",
             f"Batch 1 on this machine ({costs[0].cycle.device}), a continuing frame "
             f"(perception state and memory valid), {costs[0].cycle.repeats} timed cycles "
             "(median). FLOPs counted by torch.utils.flop_counter: grid_sample and "
             "elementwise ops are not counted (the heads' bilinear reads, the scan). The "
             "planner row includes the memory; the first four rows add up to the cycle.",
             "", parts_table(costs), "", "Memory share of the whole cycle:", "",
             "| variant | params | FLOPs | latency |", "|---|---|---|---|"]
    lines += [f"| {n} | {s['parameters']:.3%} | {s['flops']:.3%} | {s['latency']:.3%} |"
              for n, s in share.items()]
    return "\n".join(lines) + "\n"


def perception_table(run_dir: Path, fold: Fold, names: list[str]) -> str:
    """``tables/perception.md`` and ``.json`` from every camera variant's ``perception.json``;
    returns the Markdown."""
    rows, payload = [], {}
    for name in names:
        path = run_dir / fold.name / "perception" / name / "perception.json"
        if not path.is_file():
            continue
        block = json.loads(path.read_text())
        payload[name] = block
        rows.append(f"| {LABELS[name]} | {block['detection']['mean_ap']:.4f} | "
                    f"{block['detection']['nd_score']:.4f} | {block['map']['mean_ap']:.4f} "
                    f"| {block['num_samples']} |")
    text = "\n".join(
        ["# Perception of the camera variants", "",
         "Detection: nuScenes devkit DetectionEval (detection_cvpr_2019); map: Chamfer AP "
         "at 0.5 / 1.0 / 1.5 m; both on the evaluation frames with images, from the "
         "variant's own sequential run.", "",
         "| variant | detection mAP | NDS | map mAP | samples |", "|---|---|---|---|---|",
         *rows]) + "\n"
    tables = run_dir / "tables"
    write_text(tables / "perception.md", text)
    write_text(tables / "perception.json", json.dumps(payload, indent=2))
    return text


def camera_summary(summary: Path, run_dir: Path, fold: Fold, base_line: str,
                   perception: str) -> None:
    """Open a camera run's ``summary.md`` with the smoke-test note and a camera section
    (``base_line``: where the camera base started; ``perception``: the ``perception_table``
    Markdown, its title one level down)."""
    tables = run_dir / "tables"
    text = summary.read_text()
    title, _, rest = text.partition("\n")
    camera = [title, "", SMOKE_NOTE.format(scenes=", ".join(fold.eval)), "",
              "## Camera planner", "",
              f"- {base_line}",
              "- only the main pipeline (n = 1) is trained; no cross-validation",
              f"- [perception]({(tables / 'perception.md').relative_to(run_dir)}): "
              "detection mAP / NDS and map AP of every variant",
              f"- [cost_parts]({(tables / 'cost_parts.md').relative_to(run_dir)}): "
              "per-part inference cost and the memory's share of the cycle", "",
              "#" + perception, ""]  # its title one level down
    write_text(summary, "\n".join(camera) + rest)

"""Reports of evaluation runs: metrics.json, metrics.md, per_sample.csv and per-horizon plots.

Files are written through `stabledrive.outputs` (temporary names renamed into place),
``metrics.json`` last, so a directory with a ``metrics.json`` always holds a complete report.
"""

from __future__ import annotations

import csv
import io
import json
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from stabledrive.evaluation.evaluate import PerSample
from stabledrive.outputs import make_folder, write_figure, write_text
from stabledrive.provenance import provenance

METRIC_LABELS = {
    "l2_m": "L2 (m)",
    "collision_rate": "Col. rate (%)",
    "tpc_momad_m": "TPC MomAD-compatible (m)",
    "tpc_aligned_m": "TPC aligned, ours (m)",
}
NUMBER_WORDS = ("zero", "one", "two", "three", "four", "five", "six", "seven", "eight", "nine",
                "ten", "eleven", "twelve")


def style_label(style: str, horizon_s: float = 6.0) -> str:
    """A reporting style's heading; the paper style's average spans the horizon's seconds."""
    if style == "paper_per_horizon":
        seconds = int(horizon_s)
        count = NUMBER_WORDS[seconds] if seconds < len(NUMBER_WORDS) else str(seconds)
        return f"StableDrive paper style (value at each horizon; Avg. = mean of {count})"
    return "MomAD style (cumulative mean up to T s; avg = mean of 1/2/3 s)"


#: The two reporting styles with their 6 s headings (``style_label`` for other horizons).
STYLE_LABELS = {style: style_label(style) for style in ("paper_per_horizon", "momad_cumulative")}


def _scale(metric: str, value: float | None) -> float:
    """Collision rates in %; an unavailable value (None, e.g. a MomAD avg without 3 s) as NaN."""
    if value is None:
        return float("nan")
    return 100.0 * value if metric == "collision_rate" else value


def _cell(metric: str, value: float | None) -> str:
    return "–" if value is None else f"{_scale(metric, value):.3f}"


def metrics_table(runs: Sequence[tuple[str, dict[str, Any]]], style: str) -> str:
    """A Markdown table: one row per run and metric, columns 1..6 s and the style's average."""
    horizons = [k for k in runs[0][1]["reporting"][style]["l2_m"] if k != "avg"]
    header = "| run | metric | " + " | ".join(horizons) + " | avg | samples |"
    lines = [header, "|" + "---|" * (len(horizons) + 4)]
    for metric, label in METRIC_LABELS.items():
        for name, summary in runs:
            values = summary["reporting"][style][metric]
            cells = [_cell(metric, values.get(h)) for h in horizons]
            count_key = "num_tpc_aligned_samples" if metric == "tpc_aligned_m" else (
                "num_tpc_samples" if metric == "tpc_momad_m" else "num_samples")
            lines.append(f"| {name} | {label} | " + " | ".join(cells) +
                         f" | {_cell(metric, values['avg'])} | {summary[count_key]} |")
    return "\n".join(lines)


def markdown_report(name: str, summary: dict[str, Any], meta: dict[str, Any]) -> str:
    parts = [f"# Evaluation: {name}", ""]
    for key, value in meta.items():
        parts.append(f"- {key}: `{value}`")
    parts += [f"- evaluated samples: {summary['num_samples']} (TPC: {summary['num_tpc_samples']}"
              f", aligned TPC: {summary['num_tpc_aligned_samples']}); GT-colliding steps "
              f"excluded: {summary['num_gt_collision_steps_excluded']}", ""]
    for style in STYLE_LABELS:
        label = style_label(style, summary.get("horizon_s", 6.0))
        parts += [f"## {label}", "", metrics_table([(name, summary)], style), ""]
    aligned_steps = len(summary["per_step"]["tpc_aligned_m"])
    parts += [f"Horizon {summary.get('horizon_s', 6.0):g} s; aligned TPC has {aligned_steps} "
              f"steps ({aligned_steps // 2} whole seconds); collision rate in %.", ""]
    if summary.get("perception"):
        parts += perception_markdown(summary["perception"])
    return "\n".join(parts)


def perception_markdown(perception: dict[str, Any]) -> list[str]:
    """The perception section of a camera planner's ``metrics.md`` (the ``perception`` block
    of ``evaluation.perception.evaluate_camera_perception``), as lines."""
    detection, map_block = perception["detection"], perception["map"]
    lines = ["## Perception (camera planner)", "",
             f"On {perception['num_samples']} samples ({perception['samples']}).", "",
             "| task | metric | value |", "|---|---|---|",
             f"| detection | mAP | {detection['mean_ap']:.4f} |",
             f"| detection | NDS | {detection['nd_score']:.4f} |"]
    for cls, values in map_block["per_class"].items():
        if values["num_gt"]:
            lines.append(f"| map | AP {cls} | {values['AP']:.4f} |")
    lines += [f"| map | mAP | {map_block['mean_ap']:.4f} |", "",
              f"Detection: {detection['protocol']} ({detection['num_gt_boxes']} GT boxes; "
              f"`{detection['report']}`). Map: {map_block['protocol']} (`{map_block['report']}`)."
              f" Carried state used on {perception['temporal']['detection_carried']} "
              f"(detector) / {perception['temporal']['map_carried']} (map) / "
              f"{perception['temporal']['memory_valid']} (planner memory) cycles.", ""]
    return lines


def per_sample_csv(per: PerSample) -> str:
    T = per.l2_m.shape[1]
    out = io.StringIO()
    writer = csv.writer(out)
    writer.writerow(["sample_token", "scene", "scored", "tpc_scored"]
                    + [f"l2_m_{h + 1}" for h in range(T)]
                    + [f"collision_{h + 1}" for h in range(T)]
                    + [f"gt_collision_{h + 1}" for h in range(T)]
                    + [f"tpc_momad_m_{h + 1}" for h in range(T)]
                    + [f"tpc_aligned_m_{h + 1}" for h in range(per.tpc_aligned_m.shape[1])])
    for i in range(len(per.sample_tokens)):
        aligned = [f"{v:.6f}" if m else "" for v, m in zip(per.tpc_aligned_m[i],
                                                             per.tpc_aligned_mask[i])]
        writer.writerow([per.sample_tokens[i], per.scene_names[i], int(per.scored[i]),
                         int(per.tpc_scored[i])]
                        + [f"{v:.6f}" for v in per.l2_m[i]]
                        + [int(v) for v in per.collision[i]]
                        + [int(v) for v in per.gt_collision[i]]
                        + [f"{v:.6f}" for v in per.tpc_momad_m[i]] + aligned)
    return out.getvalue()


def plot_curves(runs: Sequence[tuple[str, dict[str, Any]]], path: Path) -> None:
    """Per-step curves of every metric, runs side by side (PNG)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 4, figsize=(18, 4))
    for ax, (metric, label) in zip(axes, METRIC_LABELS.items()):
        for name, summary in runs:
            values = np.asarray(summary["per_step"][metric], dtype=float)
            seconds = 0.5 * np.arange(1, len(values) + 1)
            ax.plot(seconds, _scale(metric, 1.0) * values, marker="o", ms=3, label=name)
        ax.set_xlabel("horizon (s)")
        ax.set_title(label)
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=8)
    fig.suptitle("Per-step values (not cumulative)")
    fig.tight_layout()
    try:
        write_figure(fig, path, dpi=110)
    finally:
        plt.close(fig)


def write_eval_report(out_dir: Path, name: str, per: PerSample, summary: dict[str, Any],
                      meta: dict[str, Any], curves: bool = True) -> None:
    """Write the outputs of one evaluation run into ``out_dir``: per_sample.csv, metrics.md,
    with ``curves`` curves.png (`plot_curves`, ~0.5 s on a CPU), then metrics.json."""
    out_dir = make_folder(out_dir)
    stale = out_dir / "metrics.json"
    if stale.exists():
        stale.unlink()  # the directory is incomplete until the new metrics.json lands
    full = {"name": name, **provenance(), **meta, **summary}
    write_text(out_dir / "per_sample.csv", per_sample_csv(per))
    write_text(out_dir / "metrics.md", markdown_report(name, summary, meta))
    if curves:
        plot_curves([(name, summary)], out_dir / "curves.png")
    write_text(out_dir / "metrics.json", json.dumps(full, indent=2))


def load_report(run_dir: Path) -> dict[str, Any]:
    path = Path(run_dir) / "metrics.json"
    if not path.is_file() and (Path(run_dir) / "pdm_lite_metrics.json").is_file():
        raise ValueError(f"{run_dir}: a pdm-lite run (pdm_lite_metrics.json), not a momad-6s "
                         f"one; eval compare puts momad-6s runs side by side (read its "
                         f"pdm_lite_metrics.md)")
    if not path.is_file():
        raise FileNotFoundError(f"{run_dir}: no metrics.json (not a finished evaluation run)")
    try:
        report = json.loads(path.read_text())
    except ValueError as error:  # JSONDecodeError, UnicodeDecodeError: truncated/empty
        raise ValueError(f"{path}: invalid JSON, truncated or empty? ({error})") from None
    if not isinstance(report, dict) or "reporting" not in report:
        raise ValueError(f"{path}: not a stabledrive metrics.json (no 'reporting')")
    return report


def write_comparison(run_dirs: Sequence[Path], out_dir: Path,
                     names: Sequence[str] | None = None) -> str:
    """One table (both styles) and one plot comparing several evaluation runs."""
    reports = [load_report(d) for d in run_dirs]
    labels = unique_labels(list(names) if names else [r.get("name") or Path(d).name
                                                      for r, d in zip(reports, run_dirs)],
                           run_dirs)
    runs = list(zip(labels, reports))
    text = ["# Comparison", ""]
    for d, label in zip(run_dirs, labels):
        text.append(f"- {label}: `{d}`")
    text.append("")
    by_horizon: dict[float, list[tuple[str, dict[str, Any]]]] = {}
    for label, report in runs:
        by_horizon.setdefault(float(report.get("horizon_s", 6.0)), []).append((label, report))
    for horizon_s, group in by_horizon.items():
        # Runs of different horizons never share a table (their averages span other seconds).
        prefix = f"{horizon_s:g} s horizon: " if len(by_horizon) > 1 else ""
        for style in STYLE_LABELS:
            text += [f"## {prefix}{style_label(style, horizon_s)}", "",
                     metrics_table(group, style), ""]
    markdown = "\n".join(text)
    out_dir = Path(out_dir)
    write_text(out_dir / "comparison.md", markdown)
    write_text(out_dir / "comparison.json",
                      json.dumps({label: r for label, r in runs}, indent=2))
    plot_curves(runs, out_dir / "comparison.png")
    return markdown


def unique_labels(labels: Sequence[str], run_dirs: Sequence[Path]) -> list[str]:
    """``labels`` with repeats told apart by their run directory (then by position)."""
    counts = {label: labels.count(label) for label in labels}
    unique = [f"{label} ({d})" if counts[label] > 1 else label
              for label, d in zip(labels, run_dirs)]
    return [f"{label} #{i + 1}" if unique.count(label) > 1 else label
            for i, label in enumerate(unique)]


def horizon_table(rows: Sequence[tuple[str, dict[str, Any]]], style: str,
                  spread: dict[str, dict[str, Any]] | None = None) -> str:
    """Variants as rows: L2 and collision at 1..6 s with the style's avg, TPC avg, aligned TPC avg.

    ``spread`` (label -> a summary-shaped dict of standard deviations) adds "± std" to cells,
    for cross-validation means.
    """
    if not rows:
        return "(no rows)"
    horizons = [k for k in rows[0][1]["reporting"][style]["l2_m"] if k != "avg"]
    header = ("| variant | " + " | ".join(f"L2 {h}" for h in horizons) + " | L2 avg | "
              + " | ".join(f"Col {h}" for h in horizons) + " | Col avg | TPC avg | "
              "TPC-aligned avg | samples |")
    lines = [header, "|" + "---|" * (2 * len(horizons) + 6)]
    for label, summary in rows:
        report = summary["reporting"][style]
        err = spread.get(label) if spread else None

        def cell(metric: str, key: str, report: dict = report, err: dict | None = err) -> str:
            value = _scale(metric, report[metric][key])
            if err is None:
                return f"{value:.3f}"
            return f"{value:.3f} ± {_scale(metric, err['reporting'][style][metric][key]):.3f}"

        cells = [cell("l2_m", h) for h in horizons] + [cell("l2_m", "avg")]
        cells += [cell("collision_rate", h) for h in horizons] + [cell("collision_rate", "avg")]
        cells += [cell("tpc_momad_m", "avg"), cell("tpc_aligned_m", "avg")]
        lines.append(f"| {label} | " + " | ".join(cells) + f" | {summary['num_samples']} |")
    return "\n".join(lines)


def both_styles(title: str, rows: Sequence[tuple[str, dict[str, Any]]],
                spread: dict[str, dict[str, Any]] | None = None, note: str = "") -> str:
    """A titled Markdown section with the table in both reporting styles."""
    parts = [f"# {title}", ""]
    if note:
        parts += [note, ""]
    horizon_s = rows[0][1].get("horizon_s", 6.0) if rows else 6.0
    for style in STYLE_LABELS:
        parts += [f"## {style_label(style, horizon_s)}", "", horizon_table(rows, style, spread),
                  ""]
    parts.append("Col. in %; TPC = MomAD-compatible; TPC-aligned = ours (SPEC §5).")
    return "\n".join(parts) + "\n"
